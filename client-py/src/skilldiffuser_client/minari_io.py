"""Minari datasets ⇄ the dataset format ``skilldiffuser train`` reads (docs/dataset.md, *Minari*).

Minari stores an episode of T steps as T + 1 observations (the last one after the last action)
and T actions, rewards, terminations and truncations; ours stores T observations (observation t
before action t) and T actions. So export appends a final observation — the state after the last
action when the dataset recorded it (LOReL-style state datasets: ``<key>.states`` has T + 1 rows),
otherwise the last observation again, flagged ``final_observation_repeated`` in the episode
metadata — and import drops it. A successful episode ends terminated with reward 1 on its last
step, a failed one truncated; every other reward is 0.

Image datasets whose episodes carry ``<key>.states`` export a ``Dict(image, state)`` observation.
Images are stored raw: Minari JPEG-encodes image spaces by default, which is lossy. Each episode's
Minari metadata holds ``instruction``, ``task``, ``success`` (and ``states_rows``, the rows of
``<key>.states``); the dataset metadata ``skilldiffuser`` holds our format, version, suite and
observation spec. Other extra tensors are not carried.

Datasets live under a local Minari root, ``ROOT/ID/data`` (``root`` here, else
``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``); nothing is downloaded or uploaded.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import pathlib
import warnings
from collections.abc import Iterable, Iterator
from typing import Any

import minari
import numpy as np
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id

from .dataset import FORMAT, VERSION, DatasetWriter, Recorded, Stored, read_episodes, read_manifest

ROOT_ENV = "MINARI_DATASETS_PATH"  # the only way to tell Minari where its datasets live
METADATA_KEY = "skilldiffuser"
CHUNK = 50  # episodes held in memory per write: a 64×64 image episode of 150 steps is ~2 MB


@contextlib.contextmanager
def minari_root(root: pathlib.Path | None) -> Iterator[None]:
    """Points Minari at ``root`` (if given) for the duration of the block."""
    if root is None:
        yield
        return
    old = os.environ.get(ROOT_ENV)
    os.environ[ROOT_ENV] = str(pathlib.Path(root).resolve())
    try:
        yield
    finally:
        if old is None:
            del os.environ[ROOT_ENV]
        else:
            os.environ[ROOT_ENV] = old


def check_id(dataset_id: str) -> None:
    """Raises ValueError unless ``dataset_id`` is a Minari id ``[NAMESPACE/]NAME-vVERSION``."""
    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError) as e:  # TypeError: Minari's parser on an id without a version
        raise ValueError(f"Minari dataset id {dataset_id!r} must look like [NAMESPACE/]NAME-vVERSION, "
                         "e.g. skilldiffuser/lorel-state-v0") from e


def _with_last_repeated(rows: np.ndarray) -> np.ndarray:
    return np.concatenate([rows, rows[-1:]])


def _to_minari(ep: Stored, kind: str, with_states: bool) -> tuple[EpisodeBuffer, dict[str, Any]]:
    """One of our episodes as a Minari episode buffer and its episode metadata."""
    obs, act, meta = ep.tensors["observations"], ep.tensors["actions"], ep.meta
    states = ep.tensors.get("states")
    t = len(act)
    info: dict[str, Any] = {"instruction": meta["instruction"], "task": meta["task"],
                            "success": bool(meta["success"])}
    observations: np.ndarray | dict[str, np.ndarray]
    if kind == "state":
        if states is not None and len(states) == t + 1 and np.array_equal(states[:t], obs):
            observations, repeated = states, False  # the observations plus the state after the last action
            info["states_rows"] = t + 1
        else:
            observations, repeated = _with_last_repeated(obs), True
    else:
        repeated = True  # the frame after the last action is never rendered
        observations = _with_last_repeated(obs)
        if with_states:
            if states is None:
                raise ValueError(f"episode {meta['key']} has no states tensor but the first episode has one")
            info["states_rows"] = len(states)
            state = states if len(states) == t + 1 else _with_last_repeated(states)
            observations = {"image": observations, "state": state.astype(np.float32)}
    info["final_observation_repeated"] = repeated
    rewards = np.zeros(t, np.float64)
    rewards[-1] = float(meta["success"])
    ends = np.zeros(t, bool)
    terminations, truncations = ends.copy(), ends.copy()
    (terminations if meta["success"] else truncations)[-1] = True
    return EpisodeBuffer(observations=observations, actions=act, rewards=rewards, terminations=terminations,
                         truncations=truncations, infos={}), info


def _spaces(manifest: dict, state_dim: int | None) -> tuple[spaces.Space, spaces.Box]:
    """(observation space, action space) of a dataset; ``state_dim``: the size of image datasets'
    ``<key>.states``, if they have them."""
    o = manifest["observation"]
    if o["kind"] == "state":
        obs: spaces.Space = spaces.Box(-np.inf, np.inf, tuple(o["shape"]), np.float32)
    else:
        obs = spaces.Box(0, 255, tuple(o["shape"]), np.uint8)
        if state_dim is not None:
            obs = spaces.Dict({"image": obs, "state": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)})
    a = manifest["action"]
    act = spaces.Box(np.array(a["low"], np.float32), np.array(a["high"], np.float32), dtype=np.float32)
    return obs, act


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    # Minari warns about each optional field left unset; ours have no registered Gymnasium
    # environment, and author / permalink are the user's to add (storage.update_metadata).
    with warnings.catch_warnings():
        optional = "code_permalink|author|author_email|algorithm_name|eval_env"
        warnings.filterwarnings("ignore", rf"`({optional})` is set to None", UserWarning)
        warnings.filterwarnings("ignore", "env_spec is None", UserWarning)
        yield


def export_minari(data: pathlib.Path, dataset_id: str, root: pathlib.Path | None = None
                  ) -> minari.MinariDataset:
    """Writes dataset directory ``data`` as the Minari dataset ``dataset_id`` (HDF5, under
    ``root``) and returns it; refuses an id that exists."""
    check_id(dataset_id)
    manifest = read_manifest(data)
    kind, suite = manifest["observation"]["kind"], manifest["suite"]
    episodes = read_episodes(data, manifest)
    first = next(episodes, None)
    if first is None:
        raise ValueError(f"{data} has no episodes")
    first_states = first.tensors.get("states")
    state_dim = first_states.shape[1] if kind == "image" and first_states is not None else None
    with_states = state_dim is not None
    obs_space, act_space = _spaces(manifest, state_dim)
    description = (f"SkillDiffuser {suite} demonstrations ({kind} observations), exported from the "
                   f"{FORMAT} format version {VERSION}. Episode metadata: instruction, task, success. "
                   "Reward 1 on the last step of a successful episode, else 0.")
    dataset: minari.MinariDataset | None = None
    with minari_root(root), _quiet():
        for chunk in _chunks(itertools.chain([first], episodes)):
            buffers, metas = zip(*(_to_minari(ep, kind, with_states) for ep in chunk), strict=True)
            if dataset is None:
                dataset = minari.create_dataset_from_buffers(
                    dataset_id, list(buffers), observation_space=obs_space, action_space=act_space,
                    description=description, data_format="hdf5", jpeg_encoding=False)
                dataset.storage.update_metadata({METADATA_KEY: dict(
                    format=FORMAT, version=VERSION, suite=suite, observation=manifest["observation"])})
            else:
                dataset.update_dataset_from_buffer(list(buffers))
            start = dataset.storage.total_episodes - len(metas)
            dataset.storage.update_episode_metadata(list(metas), range(start, start + len(metas)))
    assert dataset is not None, "the first chunk creates the dataset; this is a bug"
    return dataset


def _chunks(items: Iterable[Stored]) -> Iterator[list[Stored]]:
    it = iter(items)
    while chunk := list(itertools.islice(it, CHUNK)):
        yield chunk


def _shape(s: spaces.Space) -> tuple[int, ...]:
    return tuple(s.shape or ())  # None only for spaces without a fixed shape (Dict, Text, …)


def _observation_spec(space: spaces.Space) -> tuple[str, tuple[int, ...], bool]:
    """(kind, shape, with_states) of a Minari observation space we can import."""
    def image(s: spaces.Space) -> bool:
        return isinstance(s, spaces.Box) and len(_shape(s)) == 3 and _shape(s)[2] == 3 and s.dtype == np.uint8

    def state(s: spaces.Space) -> bool:
        return isinstance(s, spaces.Box) and len(_shape(s)) == 1

    if state(space) or image(space):
        return "state" if state(space) else "image", _shape(space), False
    if isinstance(space, spaces.Dict) and set(space.spaces) == {"image", "state"} \
            and image(space["image"]) and state(space["state"]):
        return "image", _shape(space["image"]), True
    raise ValueError(f"observation space {space} is not supported: Box (D,) for states, Box (H, W, 3) "
                     "uint8 for images, or Dict(image=…, state=…)")


def _action_bounds(space: spaces.Space) -> tuple[np.ndarray, np.ndarray]:
    if not (isinstance(space, spaces.Box) and len(_shape(space)) == 1):
        raise ValueError(f"action space {space} is not supported: need a Box (A,)")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise ValueError(f"action space {space} needs finite bounds (they become action.low/high)")
    return space.low.astype(np.float32), space.high.astype(np.float32)


def _instruction(ep: minari.EpisodeData, meta: dict) -> str | None:
    """The episode's instruction: its metadata's, else the first of ``infos["instruction"]``."""
    if "instruction" in meta:
        return str(meta["instruction"])
    texts = (ep.infos or {}).get("instruction")
    if texts is None or len(texts) == 0:
        return None
    first = texts[0]
    return first.decode() if isinstance(first, bytes) else str(first)


def _from_minari(ep: minari.EpisodeData, meta: dict, kind: str, with_states: bool, task: str,
                 instruction: str | None) -> tuple[Recorded, dict[str, np.ndarray]]:
    """One Minari episode as our episode and its extra tensors (``states``)."""
    t = len(ep.actions)
    text = _instruction(ep, meta) or instruction
    if not text:
        raise ValueError(f"episode {ep.id} has no instruction (episode metadata or infos 'instruction'); "
                         "pass --instruction TEXT to give every such episode one")
    # Our exports record success; otherwise reaching a terminal state is the best evidence of it.
    success = bool(meta["success"]) if "success" in meta else bool(ep.terminations[-1])
    rows = int(meta["states_rows"]) if "states_rows" in meta else None
    extra: dict[str, np.ndarray] = {}
    if with_states:
        images, state = ep.observations["image"], ep.observations["state"]
        extra["states"] = np.asarray(state[:rows], np.float32)  # rows None: all T + 1
    else:
        images = ep.observations
        if kind == "state" and rows is not None:
            extra["states"] = np.asarray(images[:rows], np.float32)
    obs = np.asarray(images[:t], np.float32 if kind == "state" else np.uint8)
    rec = Recorded(str(meta.get("task", task)), text, obs, np.asarray(ep.actions, np.float32), success)
    return rec, extra


def import_minari(dataset_id: str, out: pathlib.Path, root: pathlib.Path | None = None,
                  instruction: str | None = None, suite: str | None = None) -> pathlib.Path:
    """Writes the local Minari dataset ``dataset_id`` as a dataset directory ``out``; returns the
    manifest's path.

    ``instruction`` is used for episodes without one (else they are an error); ``suite`` defaults
    to the exported suite, else the dataset id. Episodes without our ``task`` get the dataset's
    environment id, else the dataset id.
    """
    check_id(dataset_id)
    with minari_root(root):
        dataset = minari.load_dataset(dataset_id, download=False)  # local only, never the hub
    kind, obs_shape, with_states = _observation_spec(dataset.observation_space)
    low, high = _action_bounds(dataset.action_space)
    ours = dataset.storage.metadata.get(METADATA_KEY) or {}
    env = dataset.env_spec
    task = env.id if env is not None else dataset_id
    writer = DatasetWriter(out, suite or ours.get("suite") or dataset_id, obs_shape, kind, low, high,
                           episodes_per_shard=200 if kind == "state" else 50)  # as the collectors shard
    metas = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    for ep, meta in zip(dataset.iterate_episodes(), metas, strict=True):
        try:
            rec, extra = _from_minari(ep, meta, kind, with_states, task, instruction)
        except ValueError as e:
            raise ValueError(f"{dataset_id}: {e}") from e
        writer.add(rec, extra=extra or None)
    return writer.close()
