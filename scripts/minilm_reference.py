"""Independent numpy reference for the all-MiniLM-L6-v2 language encoder.

Re-implements the BERT forward pass (6 layers, hidden 384, 12 heads, erf GELU,
LayerNorm eps 1e-12, absolute position embeddings, token_type 0) by hand from
the encoder's ``model.safetensors`` and tokenizes with the python
``tokenizers`` package reading the same ``tokenizer.json``. Sentence embedding
= attention-mask mean pool of the last hidden states, then L2 normalisation
(as in the model's modules.json: Transformer -> Pooling(mean) -> Normalize).

Computation is in float64 (weights upcast from float32), so the fixture is a
slightly more accurate target than any float32 implementation.

Writes the JSON fixture used by the Rust encoder tests (by default
``server/tests/fixtures/minilm_reference.json``).

Usage::

    bash scripts/setup-encoder.sh
    python3 -m pip install numpy safetensors "tokenizers<0.21"   # 1.0 dropped no_padding()
    python3 scripts/minilm_reference.py [--encoder-dir DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file
from tokenizers import Tokenizer

SENTENCES: list[str] = [
    "open the drawer",
    "pull the handle",
    "turn faucet left",
    "push and close a window",
    "pick a puck, and place the puck to the goal",
    "Move the BLACK mug right.",
]
NUM_LAYERS = 6
HIDDEN = 384
NUM_HEADS = 12
LN_EPS = 1e-12
MAX_LEN = 128

Weights = dict[str, np.ndarray]

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO_ROOT / "server" / "tests" / "fixtures" / "minilm_reference.json"


def default_encoder_dir() -> Path:
    """Same default as scripts/setup-encoder.sh."""
    home = os.environ.get("SKILLDIFFUSER_HOME") or str(
        Path.home() / ".local" / "share" / "skilldiffuser"
    )
    return Path(home) / "encoders" / "all-MiniLM-L6-v2"


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def load_weights(encoder_dir: Path) -> Weights:
    """Load all tensors as float64 (names carry no ``bert.`` prefix)."""
    raw = load_file(str(encoder_dir / "model.safetensors"))
    return {k: v.astype(np.float64) for k, v in raw.items() if v.dtype == np.float32}


def load_tokenizer(encoder_dir: Path) -> Tokenizer:
    """tokenizer.json hard-codes padding to 128: disable it, or pooling breaks."""
    tok = Tokenizer.from_file(str(encoder_dir / "tokenizer.json"))
    tok.no_padding()
    tok.enable_truncation(MAX_LEN)
    return tok


_erf = np.vectorize(math.erf, otypes=[np.float64])


def gelu(x: np.ndarray) -> np.ndarray:
    """Exact (erf) GELU, as BERT's ``hidden_act: gelu``."""
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def layer_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """LayerNorm over the last axis (biased variance, eps 1e-12)."""
    mean = x.mean(axis=-1, keepdims=True)
    var = ((x - mean) ** 2).mean(axis=-1, keepdims=True)
    return (x - mean) / np.sqrt(var + LN_EPS) * weight + bias


def linear(x: np.ndarray, w: Weights, name: str) -> np.ndarray:
    """PyTorch-layout linear layer: x @ W.T + b."""
    return x @ w[f"{name}.weight"].T + w[f"{name}.bias"]


def embed(ids: np.ndarray, w: Weights) -> np.ndarray:
    """Word + absolute position + token_type-0 embeddings, then LayerNorm."""
    positions = np.arange(len(ids))
    x = (
        w["embeddings.word_embeddings.weight"][ids]
        + w["embeddings.position_embeddings.weight"][positions]
        + w["embeddings.token_type_embeddings.weight"][0]
    )
    return layer_norm(
        x, w["embeddings.LayerNorm.weight"], w["embeddings.LayerNorm.bias"]
    )


def self_attention(x: np.ndarray, mask: np.ndarray, w: Weights, p: str) -> np.ndarray:
    """Multi-head scaled dot-product attention with an additive key mask."""
    seq, head_dim = x.shape[0], HIDDEN // NUM_HEADS

    def heads(name: str) -> np.ndarray:
        return (
            linear(x, w, f"{p}.attention.self.{name}")
            .reshape(seq, NUM_HEADS, head_dim)
            .transpose(1, 0, 2)
        )

    q, k, v = heads("query"), heads("key"), heads("value")
    scores = q @ k.transpose(0, 2, 1) / math.sqrt(head_dim)
    scores = scores + np.where(mask > 0, 0.0, -1e9)[None, None, :]
    scores = scores - scores.max(axis=-1, keepdims=True)
    probs = np.exp(scores)
    probs /= probs.sum(axis=-1, keepdims=True)
    context = (probs @ v).transpose(1, 0, 2).reshape(seq, HIDDEN)
    return linear(context, w, f"{p}.attention.output.dense")


def encoder_layer(x: np.ndarray, mask: np.ndarray, w: Weights, i: int) -> np.ndarray:
    """One post-LN BERT layer: attention + residual + LN, FFN + residual + LN."""
    p = f"encoder.layer.{i}"
    x = layer_norm(
        x + self_attention(x, mask, w, p),
        w[f"{p}.attention.output.LayerNorm.weight"],
        w[f"{p}.attention.output.LayerNorm.bias"],
    )
    ffn = linear(gelu(linear(x, w, f"{p}.intermediate.dense")), w, f"{p}.output.dense")
    return layer_norm(
        x + ffn, w[f"{p}.output.LayerNorm.weight"], w[f"{p}.output.LayerNorm.bias"]
    )


def forward(ids: np.ndarray, mask: np.ndarray, w: Weights) -> np.ndarray:
    """Last hidden states, shape (seq, 384)."""
    x = embed(ids, w)
    for i in range(NUM_LAYERS):
        x = encoder_layer(x, mask, w, i)
    return x


def sentence_embedding(hidden: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Attention-mask mean pool, then L2 normalisation."""
    m = mask.astype(np.float64)[:, None]
    pooled = (hidden * m).sum(axis=0) / max(m.sum(), 1e-9)
    return pooled / max(np.linalg.norm(pooled), 1e-12)


def encode(sentence: str, tok: Tokenizer, w: Weights) -> dict[str, Any]:
    """Tokenize and run one sentence; return its fixture entry."""
    enc = tok.encode(sentence)
    ids = np.array(enc.ids, dtype=np.int64)
    mask = np.array(enc.attention_mask, dtype=np.int64)
    hidden = forward(ids, mask, w)
    emb = sentence_embedding(hidden, mask)
    return {
        "text": sentence,
        "tokens": enc.tokens,
        "token_ids": enc.ids,
        "last_hidden_state": np.round(hidden, 6).tolist(),
        "embedding": np.round(emb, 8).tolist(),
    }


def pairwise_cosines(entries: list[dict[str, Any]]) -> dict[str, float]:
    """Cosine between every pair of (unit) sentence embeddings."""
    out: dict[str, float] = {}
    for i, a in enumerate(entries):
        for b in entries[i + 1 :]:
            cos = float(np.dot(a["embedding"], b["embedding"]))
            out[f"{a['text']} | {b['text']}"] = cos
    return out


def check_sanity(cosines: dict[str, float]) -> None:
    """Compare against earlier candle-matched measurements (4 decimals)."""
    expected = {
        "open the drawer | pull the handle": 0.4164,
        "open the drawer | turn faucet left": 0.2237,
        "pull the handle | turn faucet left": 0.3325,
    }
    for pair, want in expected.items():
        got = cosines[pair]
        if abs(got - want) > 5e-4:
            raise SystemExit(f"sanity check failed: cos({pair}) = {got:.4f} != {want}")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--encoder-dir", type=Path, default=default_encoder_dir())
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    weights = load_weights(args.encoder_dir)
    tok = load_tokenizer(args.encoder_dir)
    entries = [encode(s, tok, weights) for s in SENTENCES]
    cosines = pairwise_cosines(entries)
    check_sanity(cosines)
    fixture = {
        "model": "sentence-transformers/all-MiniLM-L6-v2",
        "model_safetensors_sha256": sha256_file(args.encoder_dir / "model.safetensors"),
        "how_generated": (
            "python3 scripts/minilm_reference.py: hand-written numpy BERT forward "
            "in float64 from model.safetensors, python tokenizers with no_padding(), "
            "truncation 128, token_type 0; embedding = attention-mask mean pool of "
            "last hidden states, L2-normalised. Hidden states rounded to 6 "
            "decimals, embeddings to 8."
        ),
        "sentences": entries,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(fixture, indent=1) + "\n")
    for pair, cos in cosines.items():
        print(f"cos({pair}) = {cos:.6f}")
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
