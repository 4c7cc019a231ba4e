"""Command-line entry points: ``skilldiffuser-collect`` and ``skilldiffuser-eval`` (suites ``mt10``,
``lorel`` and, for evaluation, ``lorel-compose``)."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys


def collect_main(argv: list[str] | None = None) -> int:
    """``skilldiffuser-collect mt10 --out DIR [...]``."""
    p = argparse.ArgumentParser(prog="skilldiffuser-collect", description=__doc__)
    sub = p.add_subparsers(dest="suite", required=True)
    m = sub.add_parser("mt10", help="scripted-expert demonstrations on Meta-World MT10")
    m.add_argument("--out", type=pathlib.Path, required=True, help="dataset directory to write")
    m.add_argument("--episodes-per-task", type=int, default=100)
    m.add_argument("--seed", type=int, default=0, help="benchmark seed of the first 50 goal variations")
    m.add_argument("--observation", choices=["state", "image"], default="state")
    m.add_argument("--camera", default="corner")
    m.add_argument("--size", type=int, default=64, help="image side in pixels")
    m.add_argument("--workers", type=int, default=2)
    m.add_argument("--skip-failed", action="store_true",
                   help="drop failed demonstrations instead of flagging them")
    m.add_argument("--tasks", nargs="*", default=None, help="subset of MT10 tasks (default: all ten)")
    lo = sub.add_parser("lorel", help="LOReL-style random play, labelled in hindsight")
    lo.add_argument("--out", type=pathlib.Path, required=True, help="dataset directory to write")
    lo.add_argument("--episodes", type=int, default=2000, help="episodes to play (unlabelled ones dropped)")
    lo.add_argument("--seed", type=int, default=0)
    lo.add_argument("--observation", choices=["state", "image"], default="state")
    lo.add_argument("--size", type=int, default=64, help="image side in pixels")
    lo.add_argument("--workers", type=int, default=2)
    lo.add_argument("--bias", type=float, default=0.0,
                    help="share of episodes of object-directed play (noisy experts of random motions)")
    a = p.parse_args(argv)
    if a.suite == "lorel":
        return _collect_lorel(a)
    from .collect import CollectConfig, collect_mt10  # noqa: PLC0415
    from .envs.metaworld import MT10_TASKS  # noqa: PLC0415

    cfg = CollectConfig(out=a.out, episodes_per_task=a.episodes_per_task, seed=a.seed,
                        observation=a.observation, camera=a.camera, size=a.size, workers=a.workers,
                        skip_failed=a.skip_failed, tasks=tuple(a.tasks or MT10_TASKS))
    counts = collect_mt10(cfg)
    print(f"{'task':26s} {'success':>8s} {'failed':>7s} {'steps':>7s}")
    for t, c in counts.items():
        print(f"{t:26s} {c['success']:8d} {c['failed']:7d} {c['steps']:7d}")
    tot = {k: sum(c[k] for c in counts.values()) for k in ("success", "failed", "steps")}
    print(f"{'total':26s} {tot['success']:8d} {tot['failed']:7d} {tot['steps']:7d}")
    flagged = " (failed episodes dropped)" if a.skip_failed else " (failed episodes flagged)"
    print(f"wrote {a.out / 'manifest.json'}{flagged}")
    return 0


def _collect_lorel(a: argparse.Namespace) -> int:
    from .collect_lorel import LorelCollectConfig, collect_lorel, label_statistics  # noqa: PLC0415

    cfg = LorelCollectConfig(out=a.out, episodes=a.episodes, seed=a.seed, observation=a.observation,
                             size=a.size, workers=a.workers, bias=a.bias)
    print(label_statistics(collect_lorel(cfg)))
    print(f"wrote {a.out / 'manifest.json'}")
    return 0


POLICY_HELP = ("what acts: the served model (default), uniform random actions, or the scripted "
               "experts — the references run the same starts, protocol and outputs without a server")


def _policy_argument(m: argparse.ArgumentParser) -> None:
    from .eval_common import POLICIES  # noqa: PLC0415

    m.add_argument("--policy", choices=POLICIES, default="server", help=POLICY_HELP)


def _policy(a: argparse.Namespace) -> str:
    """The chosen policy (``--expert`` is an alias of ``--policy expert``)."""
    if getattr(a, "expert", False):
        if a.policy not in ("server", "expert"):
            raise SystemExit(f"skilldiffuser-eval: --expert contradicts --policy {a.policy}")
        return "expert"
    return a.policy


def _lorel_parser(sub, name: str, help_text: str, steps: int) -> None:
    m = sub.add_parser(name, help=help_text)
    m.add_argument("--server", default="127.0.0.1:50051", help="policy server address (--policy server)")
    _policy_argument(m)
    m.add_argument("--expert", action="store_true", help="alias of --policy expert (the scripted experts)")
    m.add_argument("--repeats", type=int, default=5, help="episodes per instruction per seed")
    m.add_argument("--seeds", type=int, nargs="+", default=[0])
    m.add_argument("--tasks", nargs="*", default=None, help="subset of the tasks (their seen phrasing)"
                   if name == "lorel" else "subset of the compositions (their instructions)")
    if name == "lorel":
        m.add_argument("--categories", nargs="*", default=None,
                       help="subset of: seen, 'unseen verb', 'unseen noun', 'unseen verb+noun', human")
    m.add_argument("--workers", type=int, default=2, help="environments stepping in parallel")
    m.add_argument("--max-steps", type=int, default=None, help=f"episode length (default {steps})")
    m.add_argument("--stream", action="store_true", help="run episodes over PlanStream")
    m.add_argument("--ddim-steps", type=int, default=None, help="override the server's sampler with DDIM-k")
    m.add_argument("--montage", type=pathlib.Path, default=None,
                   help="also write a PNG of each task's first and last frame under its expert")
    m.add_argument("--out", type=pathlib.Path, default=pathlib.Path(f"runs/eval-{name}"),
                   help="results directory")


def _eval_lorel(a: argparse.Namespace) -> int:
    from .evaluate_lorel import LorelEvalConfig, evaluate_lorel, expert_montage  # noqa: PLC0415

    policy = _policy(a)
    cfg = LorelEvalConfig(server=a.server if policy == "server" else None, suite=a.suite, repeats=a.repeats,
                          seeds=tuple(a.seeds), tasks=tuple(a.tasks) if a.tasks else None,
                          categories=tuple(a.categories) if getattr(a, "categories", None) else None,
                          workers=a.workers, max_steps=a.max_steps, stream=a.stream, ddim_steps=a.ddim_steps,
                          policy=policy, out=a.out)
    evaluate_lorel(cfg)
    if a.montage:
        print(f"wrote {expert_montage(a.montage, suite=a.suite)}")
    return 0


def eval_main(argv: list[str] | None = None) -> int:
    """``skilldiffuser-eval mt10 | lorel | lorel-compose [--server ADDR | --policy random|expert] [...]``."""
    p = argparse.ArgumentParser(prog="skilldiffuser-eval")
    sub = p.add_subparsers(dest="suite", required=True)
    m = sub.add_parser("mt10", help="success rates on Meta-World MT10 (a running server, or a reference)")
    m.add_argument("--server", default="127.0.0.1:50051", help="policy server address (--policy server)")
    _policy_argument(m)
    m.add_argument("--episodes", type=int, default=10, help="episodes per task per seed")
    m.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    m.add_argument("--tasks", nargs="*", default=None)
    m.add_argument("--workers", type=int, default=2, help="environments stepping in parallel")
    m.add_argument("--max-steps", type=int, default=500)
    m.add_argument("--instructions", type=pathlib.Path, help="JSON: task → list of instructions to evaluate")
    m.add_argument("--stream", action="store_true", help="run episodes over PlanStream")
    m.add_argument("--ddim-steps", type=int, default=None, help="override the server's sampler with DDIM-k")
    m.add_argument("--camera", default="corner", help="camera of image observations (image models)")
    m.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/eval-mt10"),
                   help="results directory")
    _lorel_parser(sub, "lorel", "the 77 LOReL instructions × repeats, 20 steps (Tables 1–2)", 20)
    _lorel_parser(sub, "lorel-compose", "the 12 LOReL compositions × repeats, 40 steps", 40)
    a = p.parse_args(argv)
    if a.suite in ("lorel", "lorel-compose"):
        return _eval_lorel(a)
    from .evaluate import EvalConfig, evaluate_mt10  # noqa: PLC0415

    instructions = json.loads(a.instructions.read_text()) if a.instructions else None
    cfg = EvalConfig(server=a.server if a.policy == "server" else None, episodes=a.episodes,
                     seeds=tuple(a.seeds),
                     tasks=tuple(a.tasks) if a.tasks else None, workers=a.workers, max_steps=a.max_steps,
                     instructions=instructions, stream=a.stream, ddim_steps=a.ddim_steps, out=a.out,
                     camera=a.camera, policy=a.policy)
    evaluate_mt10(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(collect_main())
