"""Writes (and reads back) the dataset format that ``skilldiffuser train`` reads (docs/dataset.md).

A directory with ``manifest.json`` and safetensors shards; episode ``key`` holds
``<key>.observations`` ``(T, *obs_shape)`` (float32 states or uint8 HWC images) and
``<key>.actions`` ``(T, A)`` float32, action t taken at observation t.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from safetensors.numpy import load_file, save_file

FORMAT = "skilldiffuser-dataset"
VERSION = 1


@dataclass
class Recorded:
    """One recorded episode."""

    task: str
    instruction: str
    observations: np.ndarray
    actions: np.ndarray
    success: bool


class DatasetWriter:
    """Collects episodes and writes them in shards of ``episodes_per_shard``."""

    def __init__(self, out: pathlib.Path, suite: str, obs_shape: tuple[int, ...], obs_kind: str,
                 action_low: np.ndarray, action_high: np.ndarray, episodes_per_shard: int = 200):
        self.out = pathlib.Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.suite, self.obs_shape, self.obs_kind = suite, tuple(obs_shape), obs_kind
        self.low, self.high = np.asarray(action_low, np.float32), np.asarray(action_high, np.float32)
        self.per_shard = episodes_per_shard
        self.episodes: list[dict] = []
        self.shards: list[str] = []
        self._pending: dict[str, np.ndarray] = {}

    def add(self, ep: Recorded, extra: dict[str, np.ndarray] | None = None) -> None:
        """Adds one episode (checked against the dataset's spec); ``extra`` tensors are stored as
        ``<key>.<name>`` (the trainer ignores them)."""
        obs = np.ascontiguousarray(ep.observations)
        act = np.ascontiguousarray(ep.actions, dtype=np.float32)
        want = np.uint8 if self.obs_kind == "image" else np.float32
        if obs.dtype != want or obs.shape[1:] != self.obs_shape or len(obs) != len(act):
            raise ValueError(f"episode observations {obs.dtype}{obs.shape} / actions {act.shape} "
                             "do not match the spec")
        key = f"ep{len(self.episodes):06d}"
        self._pending[f"{key}.observations"] = obs
        self._pending[f"{key}.actions"] = act
        for name, t in (extra or {}).items():
            self._pending[f"{key}.{name}"] = np.ascontiguousarray(t)
        self.episodes.append(dict(shard=len(self.shards), key=key, instruction=ep.instruction, task=ep.task,
                                  length=len(act), success=bool(ep.success)))
        if sum(1 for k in self._pending if k.endswith(".actions")) >= self.per_shard:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        name = f"shard-{len(self.shards):05d}.safetensors"
        save_file(self._pending, str(self.out / name))
        self.shards.append(name)
        self._pending = {}

    def close(self) -> pathlib.Path:
        """Writes the last shard and the manifest; returns the manifest's path."""
        self._flush()
        dtype = "uint8" if self.obs_kind == "image" else "float32"
        manifest = dict(
            format=FORMAT, version=VERSION, suite=self.suite,
            observation=dict(kind=self.obs_kind, shape=list(self.obs_shape), dtype=dtype),
            action=dict(shape=[len(self.low)], dtype="float32", low=self.low.tolist(),
                        high=self.high.tolist()),
            shards=self.shards, episodes=self.episodes,
        )
        path = self.out / "manifest.json"
        path.write_text(json.dumps(manifest, indent=1))
        return path


@dataclass
class Stored:
    """One episode read back from a dataset: its manifest entry and its tensors by name
    (``observations``, ``actions`` and any extra such as ``states``)."""

    meta: dict
    tensors: dict[str, np.ndarray]


def read_manifest(data: pathlib.Path) -> dict:
    """The manifest of dataset ``data``, checked to be this format and version."""
    path = pathlib.Path(data) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: {data} is not a dataset directory")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise ValueError(f"{path}: format {manifest.get('format')!r} version {manifest.get('version')!r}, "
                         f"expected {FORMAT!r} version {VERSION}")
    return manifest


def read_episodes(data: pathlib.Path, manifest: dict) -> Iterator[Stored]:
    """The episodes of ``data`` in manifest order, loading one shard at a time."""
    shard: dict[str, np.ndarray] = {}
    loaded = -1
    for meta in manifest["episodes"]:
        if meta["shard"] != loaded:  # writers fill shards in episode order: each is loaded once
            loaded = meta["shard"]
            shard = load_file(str(pathlib.Path(data) / manifest["shards"][loaded]))
        prefix = meta["key"] + "."
        yield Stored(meta, {k[len(prefix):]: v for k, v in shard.items() if k.startswith(prefix)})
