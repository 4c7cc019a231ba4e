"""Independent numpy reference for the frozen EfficientNet-Lite0 image encoder.

Regenerate the Rust test fixture (renders a Meta-World frame, then runs this
forward pass on the PNG it wrote)::

    bash scripts/setup-encoder.sh
    MUJOCO_GL=egl python3 scripts/efficientnet_reference.py --fixture

Features of any 64x64 RGB PNG (no simulator needed)::

    python3 scripts/efficientnet_reference.py --image FRAME.png [--out FEATURES.json]

This script *defines* the encoder the Rust code implements
(``server/src/policy/encoders/efficientnet.rs``):

- input: ``(H, W, 3)`` uint8 RGB, ``x = (pixel - 127) / 128`` (TF EfficientNet-Lite
  preprocessing);
- every convolution pads TensorFlow-"SAME": ``out = ceil(n / s)``, ``pad_total =
  max((out - 1) * s + k - n, 0)``, ``pad_before = pad_total // 2``, the rest after
  (zeros), per spatial dimension;
- BatchNorm in inference form, eps 1e-3; activation ReLU6;
- stem: 3x3 stride-2 conv 3->32 (no bias), ``_bn0``, ReLU6;
- 16 MBConv blocks without squeeze-excite (see ``STAGES``): [1x1 expand conv,
  ``_bn0``, ReLU6 if expand != 1], kxk depthwise conv (stage stride on the stage's
  first block), ``_bn1``, ReLU6, 1x1 project conv, ``_bn2``, and a residual add when
  stride == 1 and channels in == out (no drop-connect: inference);
- features after block ``b`` (0-based: blocks 0..b run) flattened channels-last
  ``(h, w, c)``; the fixture holds b = 10 (4x4x112) and b = 15 (2x2x320).

Weights are the converted ``model.safetensors`` (``scripts/convert_efficientnet.py``),
upcast to float64: the computation is float64, so the fixture is a slightly more
accurate target than any float32 implementation.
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
from PIL import Image
from safetensors.numpy import load_file

# The 7 stages: (repeats, kernel, stride of the first block, expand ratio, out channels).
STAGES: list[tuple[int, int, int, int, int]] = [
    (1, 3, 1, 1, 16),
    (2, 3, 2, 6, 24),
    (2, 5, 2, 6, 40),
    (3, 3, 2, 6, 80),
    (3, 5, 1, 6, 112),
    (4, 5, 2, 6, 192),
    (1, 3, 1, 6, 320),
]
STEM_CHANNELS = 32
NUM_BLOCKS = 16
BN_EPS = 1e-3
IMAGE_SIZE = 64
FIXTURE_BLOCKS = (10, 15)

# The fixture frame: first reset observation of this MT10 task / goal variation.
RENDER = {
    "task": "pick-place-v3",
    "benchmark": "metaworld.MT10(seed=0)",
    "variation": 0,
    "reset_seed": 0,
    "camera": "corner",
    "size": IMAGE_SIZE,
}

Weights = dict[str, np.ndarray]

REPO_ROOT = Path(__file__).resolve().parent.parent
FIXTURE_DIR = REPO_ROOT / "server" / "tests" / "fixtures" / "efficientnet"


def default_weights() -> Path:
    """Same path as scripts/setup-encoder.sh installs to."""
    home = os.environ.get("SKILLDIFFUSER_HOME") or str(
        Path.home() / ".local" / "share" / "skilldiffuser"
    )
    return Path(home) / "encoders" / "efficientnet-lite0" / "model.safetensors"


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def block_specs() -> list[dict[str, int]]:
    """Per-block shape (c_in, expanded, c_out, kernel, stride) from ``STAGES``."""
    specs, c_in = [], STEM_CHANNELS
    for repeats, kernel, stride, expand, c_out in STAGES:
        for r in range(repeats):
            specs.append(
                {
                    "c_in": c_in,
                    "expanded": c_in * expand,
                    "c_out": c_out,
                    "kernel": kernel,
                    "stride": stride if r == 0 else 1,
                }
            )
            c_in = c_out
    assert len(specs) == NUM_BLOCKS
    return specs


def load_weights(path: Path) -> Weights:
    """Load the converted tensors as float64 and check them against ``STAGES``."""
    raw = load_file(str(path))
    w = {k: v.astype(np.float64) for k, v in raw.items()}
    check_shapes(w)
    return w


def check_shapes(w: Weights) -> None:
    """Assert the kernel/channel table matches the weight shapes (strides have none)."""
    expected: dict[str, tuple[int, ...]] = {
        "_conv_stem.weight": (STEM_CHANNELS, 3, 3, 3)
    }

    def bn(prefix: str, c: int) -> None:
        for s in ("weight", "bias", "running_mean", "running_var"):
            expected[f"{prefix}.{s}"] = (c,)

    bn("_bn0", STEM_CHANNELS)
    for i, b in enumerate(block_specs()):
        p = f"_blocks.{i}"
        if b["expanded"] != b["c_in"]:
            expected[f"{p}._expand_conv.weight"] = (b["expanded"], b["c_in"], 1, 1)
            bn(f"{p}._bn0", b["expanded"])
        k = b["kernel"]
        expected[f"{p}._depthwise_conv.weight"] = (b["expanded"], 1, k, k)
        bn(f"{p}._bn1", b["expanded"])
        expected[f"{p}._project_conv.weight"] = (b["c_out"], b["expanded"], 1, 1)
        bn(f"{p}._bn2", b["c_out"])
    got = {k: tuple(v.shape) for k, v in w.items()}
    assert set(got) == set(expected), (
        f"tensor names differ: missing {sorted(set(expected) - set(got))}, "
        f"extra {sorted(set(got) - set(expected))}"
    )
    for name, shape in expected.items():
        assert got[name] == shape, f"{name}: shape {got[name]}, table says {shape}"
    for name, v in w.items():
        assert np.isfinite(v).all(), f"{name} has non-finite values"
        if name.endswith("running_var"):
            assert (v >= 0).all(), f"{name} has negative variances"


def same_pad(x: np.ndarray, k: int, s: int) -> tuple[np.ndarray, int, int]:
    """Zero-pad an (H, W, C) map TF-"SAME" style; return it and the output size."""
    pads, outs = [], []
    for n in x.shape[:2]:
        out = math.ceil(n / s)
        total = max((out - 1) * s + k - n, 0)
        pads.append((total // 2, total - total // 2))
        outs.append(out)
    return np.pad(x, [*pads, (0, 0)]), outs[0], outs[1]


def conv2d(x: np.ndarray, weight: np.ndarray, stride: int) -> np.ndarray:
    """Dense kxk conv, (H, W, Cin) -> (Ho, Wo, Cout); weight (Cout, Cin, k, k), no bias."""
    k = weight.shape[2]
    xp, ho, wo = same_pad(x, k, stride)
    out = np.zeros((ho, wo, weight.shape[0]))
    for dy in range(k):
        for dx in range(k):
            patch = xp[
                dy : dy + stride * (ho - 1) + 1 : stride,
                dx : dx + stride * (wo - 1) + 1 : stride,
            ]
            out += patch @ weight[:, :, dy, dx].T
    return out


def conv1x1(x: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Pointwise conv, (H, W, Cin) -> (H, W, Cout); weight (Cout, Cin, 1, 1)."""
    return x @ weight[:, :, 0, 0].T


def depthwise_conv(x: np.ndarray, weight: np.ndarray, stride: int) -> np.ndarray:
    """Depthwise kxk conv, (H, W, C) -> (Ho, Wo, C); weight (C, 1, k, k)."""
    k = weight.shape[2]
    xp, ho, wo = same_pad(x, k, stride)
    out = np.zeros((ho, wo, x.shape[2]))
    for dy in range(k):
        for dx in range(k):
            patch = xp[
                dy : dy + stride * (ho - 1) + 1 : stride,
                dx : dx + stride * (wo - 1) + 1 : stride,
            ]
            out += patch * weight[:, 0, dy, dx]
    return out


def batch_norm(x: np.ndarray, w: Weights, prefix: str) -> np.ndarray:
    """Inference BatchNorm over the channel (last) axis, eps 1e-3."""
    mean, var = w[f"{prefix}.running_mean"], w[f"{prefix}.running_var"]
    return (x - mean) / np.sqrt(var + BN_EPS) * w[f"{prefix}.weight"] + w[
        f"{prefix}.bias"
    ]


def relu6(x: np.ndarray) -> np.ndarray:
    return np.clip(x, 0.0, 6.0)


def mbconv(x: np.ndarray, w: Weights, i: int, spec: dict[str, int]) -> np.ndarray:
    """One MBConv block (no squeeze-excite)."""
    p = f"_blocks.{i}"
    h = x
    if spec["expanded"] != spec["c_in"]:
        h = relu6(batch_norm(conv1x1(h, w[f"{p}._expand_conv.weight"]), w, f"{p}._bn0"))
    h = depthwise_conv(h, w[f"{p}._depthwise_conv.weight"], spec["stride"])
    h = relu6(batch_norm(h, w, f"{p}._bn1"))
    h = batch_norm(conv1x1(h, w[f"{p}._project_conv.weight"]), w, f"{p}._bn2")
    if spec["stride"] == 1 and spec["c_in"] == spec["c_out"]:
        h = h + x
    return h


def preprocess(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) RGB -> float (pixel - 127) / 128."""
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3, (
        image.shape
    )
    return (image.astype(np.float64) - 127.0) / 128.0


def forward(
    image: np.ndarray, w: Weights, taps: tuple[int, ...]
) -> dict[int, np.ndarray]:
    """Feature maps (h, w, c) after each block index in ``taps``."""
    x = relu6(
        batch_norm(conv2d(preprocess(image), w["_conv_stem.weight"], 2), w, "_bn0")
    )
    out: dict[int, np.ndarray] = {}
    for i, spec in enumerate(block_specs()[: max(taps) + 1]):
        x = mbconv(x, w, i, spec)
        if i in taps:
            out[i] = x
    return out


def self_test_convs() -> None:
    """Vectorised convs against a naive per-output-pixel loop on random data."""
    rng = np.random.default_rng(0)
    for n, k, s in [(7, 3, 2), (8, 3, 2), (8, 5, 2), (5, 5, 1), (4, 3, 1)]:
        x = rng.standard_normal((n, n, 3))
        wd = rng.standard_normal((4, 3, k, k))
        wdw = rng.standard_normal((3, 1, k, k))
        out = math.ceil(n / s)
        total = max((out - 1) * s + k - n, 0)
        before = total // 2
        naive = np.zeros((out, out, 4))
        naive_dw = np.zeros((out, out, 3))
        for oy in range(out):
            for ox in range(out):
                for dy in range(k):
                    for dx in range(k):
                        iy, ix = oy * s + dy - before, ox * s + dx - before
                        if 0 <= iy < n and 0 <= ix < n:
                            naive[oy, ox] += wd[:, :, dy, dx] @ x[iy, ix]
                            naive_dw[oy, ox] += wdw[:, 0, dy, dx] * x[iy, ix]
        assert np.allclose(conv2d(x, wd, s), naive), (n, k, s)
        assert np.allclose(depthwise_conv(x, wdw, s), naive_dw), (n, k, s)


def check_features(name: str, feats: np.ndarray) -> None:
    """Features must be finite and not all zero; print their statistics."""
    if not np.isfinite(feats).all():
        raise SystemExit(f"sanity check failed: {name} has non-finite values")
    if not np.any(feats):
        raise SystemExit(f"sanity check failed: {name} is all zero")
    print(
        f"{name} {list(feats.shape)}: mean {feats.mean():.6f} std {feats.std():.6f} "
        f"min {feats.min():.4f} max {feats.max():.4f}"
    )


def round_sig(values: np.ndarray, digits: int = 6) -> list[float]:
    """Round to ``digits`` significant digits (as JSON floats)."""
    return [float(f"{v:.{digits}g}") for v in values.reshape(-1)]


def read_png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def render_frame() -> np.ndarray:
    """The fixture frame: first reset observation of pick-place-v3, corner camera, 64x64."""
    # Imported here: heavy, and only the --fixture mode needs the simulator.
    from skilldiffuser_client.envs.metaworld import Mt10Env, make_mt10

    env = Mt10Env(
        RENDER["task"],
        make_mt10(0),
        observation="image",
        camera=RENDER["camera"],
        size=IMAGE_SIZE,
    )
    try:
        obs, _ = env.reset(RENDER["variation"], seed=RENDER["reset_seed"])
    finally:
        env.close()  # without it the EGL context errors at interpreter exit
    return obs


def features_doc(
    image_name: str, weights: Path, feats: dict[int, np.ndarray]
) -> dict[str, Any]:
    """The JSON fixture for one image."""
    doc: dict[str, Any] = {
        "image": image_name,
        "weights_sha256": sha256_file(weights),
        "preprocess": "uint8 RGB (H, W, 3) -> (pixel - 127) / 128",
        "how_generated": (
            "python3 scripts/efficientnet_reference.py --fixture: numpy EfficientNet-Lite0 "
            "forward in float64 (TF-SAME padding, BatchNorm eps 1e-3, ReLU6, no SE); block_N "
            "= output of _blocks.N (blocks 0..N run), flattened (h, w, c); 6 significant digits."
        ),
        "render": RENDER,
    }
    for b, x in feats.items():
        doc[f"block_{b}"] = round_sig(x)
        doc[f"block_{b}_shape"] = list(x.shape)
    return doc


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=default_weights())
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument(
        "--fixture",
        action="store_true",
        help=f"render the frame and rewrite {FIXTURE_DIR.relative_to(REPO_ROOT)}/",
    )
    mode.add_argument("--image", type=Path, help="a 64x64 RGB PNG to encode")
    parser.add_argument(
        "--out", type=Path, help="with --image: write the features JSON here"
    )
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    self_test_convs()
    weights = load_weights(args.weights)
    if args.fixture:
        FIXTURE_DIR.mkdir(parents=True, exist_ok=True)
        image_path = FIXTURE_DIR / "frame.png"
        Image.fromarray(render_frame(), "RGB").save(image_path, format="PNG")
        out = FIXTURE_DIR / "features.json"
    else:
        image_path, out = args.image, args.out
    image = read_png(image_path)  # the features are of the PNG exactly as stored
    assert image.shape == (IMAGE_SIZE, IMAGE_SIZE, 3), image.shape
    feats = forward(image, weights, FIXTURE_BLOCKS)
    for b, x in feats.items():
        check_features(f"block_{b}", x)
    if out is not None:
        doc = features_doc(image_path.name, args.weights, feats)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {out} ({out.stat().st_size} bytes)")
    for b, x in feats.items():
        print(f"block_{b} first values: {round_sig(x)[:5]}")


if __name__ == "__main__":
    main()
