#!/usr/bin/env python3
"""Would snapping each instruction to its nearest training instruction help? An estimate from a
LOReL-style evaluation's results, without serving anything.

Encodes every evaluated phrasing and every training instruction of the served model (its
results.json lists them) with the frozen all-MiniLM-L6-v2 sentence embedding (the numpy reference,
scripts/minilm_reference.py), and prints per rephrasing category how often the nearest training
instruction (cosine) names the task's own motion. Then it estimates the task average if the
server planned with that nearest instruction instead: an evaluation episode is fixed by (task,
seed, repeat) — its start and its episode seed do not depend on the phrasing, and plans are
deterministic given the seed — so an episode whose nearest instruction is the task's seen
phrasing would be that seen episode exactly; one whose nearest instruction names another motion
is counted as a failure (a lower bound).

    python3 -m pip install numpy safetensors "tokenizers<0.21"
    python3 scripts/probe_grounding.py docs/results/lorel-state/results.json [--single-motion]

``--single-motion`` keeps only training instructions of one motion (no " and ") as candidates.
``--word-weight W`` scores a candidate as (1 − W) × the sentence cosine + W × a word match (per
word of the candidate, its best cosine with a word of the phrasing, each word encoded alone,
averaged); 0, the default, is the sentence cosine alone, as the server scores (the word match was
measured and not adopted, docs/grounding.md). ``--validation FILE``
(``scripts/grounding_validation.json``) instead prints, per word weight, how many of the file's
phrasings find their own one-motion instruction.
``--instructions-out FILE`` writes every evaluated phrasing replaced by its nearest training
instruction, per task and category, for ``skilldiffuser-eval lorel --instructions FILE`` (the
exact snapped evaluation); ``--snapped-results`` reads that evaluation's results.json back and
prints the exact task average with every evaluated phrasing weighted as in the 77 (the evaluation
runs each distinct instruction of a task once, so phrasings that snap alike share episodes).
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import re
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import minilm_reference as minilm  # a sibling script, not a package


def words(text: str) -> list[str]:
    return re.findall(r"[^\W\d_]+", text.lower())


def nearest_of(text: str, candidates: list[str], embed, word_weight: float) -> str:
    """The best-scoring candidate, scored as ``policy/grounding.rs`` does (without its parts)."""
    own = [embed(v) for v in words(text)]

    def score(c: str) -> float:
        sentence = float(embed(c) @ embed(text))
        if word_weight == 0 or not own or not words(c):
            return sentence
        match = np.mean([max(float(embed(u) @ v) for v in own) for u in words(c)])
        return (1 - word_weight) * sentence + word_weight * float(match)

    return max(candidates, key=score)


def validate(phrasings: dict[str, list[str]], embed) -> None:
    motions = [m for m in phrasings if not m.startswith("_")]
    for weight in (0.0, 0.3, 0.5, 0.7, 1.0):
        misses = [(x, g) for m in motions for x in phrasings[m] if (g := nearest_of(x, motions, embed, weight)) != m]
        n = sum(len(phrasings[m]) for m in motions)
        print(f"word weight {weight:.1f}: {n - len(misses)}/{n} find their own motion")
        for x, g in misses:
            print(f"    {x!r} -> {g!r}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", type=pathlib.Path, nargs="?")
    p.add_argument("--word-weight", type=float, default=0.0, help="weight of the word match (the server: 0)")
    p.add_argument("--validation", type=pathlib.Path, help="phrasings per one-motion instruction (JSON)")
    p.add_argument("--encoder-dir", type=pathlib.Path, default=minilm.default_encoder_dir())
    p.add_argument("--single-motion", action="store_true", help="candidates: one-motion instructions only")
    p.add_argument("--instructions-out", type=pathlib.Path, help="write the snapped instructions file here")
    p.add_argument("--snapped-results", type=pathlib.Path, help="results.json of the snapped evaluation")
    a = p.parse_args()
    tok, w = minilm.load_tokenizer(a.encoder_dir), minilm.load_weights(a.encoder_dir)
    cache: dict[str, np.ndarray] = {}

    def embed(text: str) -> np.ndarray:
        if text not in cache:
            cache[text] = np.asarray(minilm.encode(text, tok, w)["embedding"])
        return cache[text]

    if a.validation:
        validate(json.loads(a.validation.read_text()), embed)
        return
    if a.results is None:
        p.error("give a results.json or --validation FILE")
    r = json.loads(a.results.read_text())
    training = [t for t in r["server"]["training_instructions"] if not (a.single_motion and " and " in t)]
    episodes = r["episodes"]
    nearest = {ins: nearest_of(ins, training, embed, a.word_weight) for ins in {e["instruction"] for e in episodes}}
    right: dict[str, list[bool]] = collections.defaultdict(list)
    for task, ins, cat in sorted({(e["task"], e["instruction"], e["category"]) for e in episodes}):
        right[cat].append(nearest[ins] == task)
        if nearest[ins] != task:
            print(f"  {task:22s} {ins:36s} -> {nearest[ins]}")
    for cat, v in right.items():
        print(f"{cat:18s} nearest training instruction is the task's own: {sum(v)}/{len(v)}")
    if a.instructions_out:
        snapped_file: dict[str, dict[str, list[str]]] = collections.defaultdict(dict)
        for e in episodes:
            if e["seed"] == episodes[0]["seed"] and e["repeat"] == 0:  # each phrasing once
                snapped_file[e["task"]].setdefault(e["category"], []).append(nearest[e["instruction"]])
        a.instructions_out.write_text(json.dumps(snapped_file, indent=1) + "\n")
    seen = {(e["task"], e["seed"], e["repeat"]): e["success"] for e in episodes if e["category"] == "seen"}
    now: dict[str, list[bool]] = collections.defaultdict(list)
    snapped: dict[str, list[bool]] = collections.defaultdict(list)
    for e in episodes:
        now[e["task"]].append(bool(e["success"]))
        own = nearest[e["instruction"]] == e["task"]
        snapped[e["task"]].append(bool(own and seen[(e["task"], e["seed"], e["repeat"])]))
    rows = [("as evaluated", now), ("snapped (lower bound)", snapped)]
    if a.snapped_results:
        ran = {(e["task"], e["instruction"], e["seed"], e["repeat"]): bool(e["success"])
               for e in json.loads(a.snapped_results.read_text())["episodes"]}
        exact: dict[str, list[bool]] = collections.defaultdict(list)
        for e in episodes:
            exact[e["task"]].append(ran[(e["task"], nearest[e["instruction"]], e["seed"], e["repeat"])])
        rows.append(("snapped (exact)", exact))
    for name, d in rows:
        rates = {t: float(np.mean(v)) for t, v in d.items()}
        per_task = " ".join(f"{t} {100 * x:.1f}" for t, x in rates.items())
        print(f"{name:22s} task average {100 * np.mean(list(rates.values())):.1f}%  ({per_task})")


if __name__ == "__main__":
    main()
