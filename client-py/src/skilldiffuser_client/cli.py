"""Command-line entry points: ``skilldiffuser-collect`` and ``skilldiffuser-eval`` (suites ``mt10``,
``lorel`` and, for evaluation, ``lorel-compose``)."""

from __future__ import annotations

import argparse
import dataclasses
import os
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
    lo.add_argument("--pairs", type=float, default=0.0,
                    help="share of the directed episodes that direct two motions of different objects "
                         "in turn (40 steps)")
    lo.add_argument("--phrasings", choices=["seen", "varied"], default="seen",
                    help="label words: the seen phrasing only, or drawn from a grammar that shares "
                         "no word with the evaluation's unseen phrasings")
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
                             size=a.size, workers=a.workers, bias=a.bias,
                             pairs=a.pairs, phrasings=a.phrasings)
    print(label_statistics(collect_lorel(cfg)))
    print(f"wrote {a.out / 'manifest.json'}")
    return 0


POLICY_HELP = ("what acts: the served model (default), uniform random actions, or the scripted "
               "experts — the references run the same starts, protocol and outputs without a server")


def _suites():
    """The evaluation suites, one subcommand each."""
    from .evaluate import Mt10Suite  # noqa: PLC0415 — simulator imports: not for skilldiffuser-collect
    from .evaluate_lorel import LorelComposeSuite, LorelSuite  # noqa: PLC0415

    return {s.name: s for s in (Mt10Suite, LorelSuite, LorelComposeSuite)}


def _common_arguments(m: argparse.ArgumentParser, suite) -> None:
    """The flags every suite takes (dest = the EvalOptions field; unset = the config's default)."""
    from .eval_common import POLICIES  # noqa: PLC0415
    from .runner import LOCAL_RAY  # noqa: PLC0415

    d = suite.config_type(suite=suite.name)
    m.add_argument("--server", help=f"policy server address (--policy server; default {d.server})")
    m.add_argument("--policy", choices=POLICIES, help=POLICY_HELP)
    seeds = " ".join(map(str, d.seeds))
    m.add_argument("--seeds", type=int, nargs="+", help=f"evaluation seeds (default {seeds})")
    m.add_argument("--workers", type=int, help=f"environments stepping in parallel (default {d.workers})")
    m.add_argument("--instructions", type=pathlib.Path, metavar="FILE",
                   help='JSON: task → list of phrasings (or → {category: list}) to evaluate instead of the '
                        "suite's own; see client-py/examples/instructions-*.json")
    m.add_argument("--stream", action="store_true", default=None, help="run episodes over PlanStream")
    m.add_argument("--ddim-steps", type=int, help="override the server's sampler with DDIM-k")
    m.add_argument("--ray", nargs="?", const=LOCAL_RAY, metavar="ADDRESS",
                   help="run episodes as Ray tasks on the cluster at ADDRESS (e.g. auto, ray://host:10001) "
                        "or, without one, on a new local cluster of --workers CPUs")
    m.add_argument("--out", type=pathlib.Path, help=f"results directory (default {d.out})")
    m.add_argument("--api-key", help="API key for a server started with --api-key (default: "
                                     "$SKILLDIFFUSER_API_KEY; the environment keeps it out of `ps`)")
    m.add_argument("--tls-ca", type=pathlib.Path, metavar="FILE",
                   help="connect with TLS, trusting this CA certificate (PEM) for the server's "
                        "(default: $SKILLDIFFUSER_TLS_CA)")


def _connection_settings(a: argparse.Namespace) -> None:
    """--api-key and --tls-ca into the environment, where every connection of the evaluation
    reads them (:func:`.eval_common.connect`), worker processes and a local Ray cluster included."""
    from .eval_common import API_KEY_ENV, TLS_CA_ENV  # noqa: PLC0415

    if a.api_key:
        os.environ[API_KEY_ENV] = a.api_key
    if a.tls_ca:
        if not a.tls_ca.is_file():
            raise SystemExit(f"skilldiffuser-eval: --tls-ca {a.tls_ca}: no such file")
        os.environ[TLS_CA_ENV] = str(a.tls_ca.resolve())


def eval_main(argv: list[str] | None = None) -> int:
    """``skilldiffuser-eval SUITE [--server ADDR | --policy random|expert] [...]`` for every suite."""
    p = argparse.ArgumentParser(prog="skilldiffuser-eval")
    sub = p.add_subparsers(dest="suite", required=True)
    suites = _suites()
    for name, suite in suites.items():
        m = sub.add_parser(name, help=suite.help)
        _common_arguments(m, suite)
        suite.add_arguments(m)
    a = p.parse_args(argv)
    _connection_settings(a)
    suite = suites[a.suite]
    names = {f.name for f in dataclasses.fields(suite.config_type)} - {"suite"}
    fields = {k: v for k, v in vars(a).items() if k in names and v is not None}
    try:
        if "instructions" in fields:
            from .suite import load_instructions  # noqa: PLC0415

            fields["instructions"] = load_instructions(fields["instructions"])
        cfg = suite.config_from_args(fields)
        run = suite(cfg)
        run.episodes()  # unknown tasks, categories or phrasings: a message, not a traceback
    except ValueError as e:
        raise SystemExit(f"skilldiffuser-eval {a.suite}: {e}") from e
    from .runner import evaluate  # noqa: PLC0415

    evaluate(run)
    suite.after(cfg, a)
    return 0


if __name__ == "__main__":
    sys.exit(collect_main())
