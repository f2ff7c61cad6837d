"""Demonstrations from files: a local Minari dataset or a robomimic HDF5 file in, a Minari dataset out.

`--set policy.demos=minari:DIR` or `--set policy.demos=robomimic:FILE` replaces a task's own scripted
demonstrations by every episode of a file. The file is read, checked against the task (observation and
action shapes, finite values, actions in [-1, 1], the action space of every suite) and cached like the
built-in demonstrations, under a key made of its content's SHA-256 (its path is provenance only: a moved
file keeps its cache, an edited one gets a new key).

- Minari: DIR is a dataset's folder (the one `minari` writes under MINARI_DATASETS_PATH, holding data/)
  or its data/ folder. Observations and actions must be Box spaces. An episode succeeded when its infos
  carry a true "success" (Meta-World's and robosuite's convention); without that key success is unknown
  and counted as false.
- robomimic: FILE holds data/demo_*/{actions, rewards, dones, obs/<key>}. The observation is the
  concatenation of `policy.demo_obs_keys` in that order (a suite may declare its own default,
  `Suite.robomimic_obs_keys`). An episode succeeded when its last `dones` is 1, robomimic's convention.

`write_minari` writes the harness's own demonstrations as a Minari dataset (`bench demos --export
minari DIR`) that `minari.load_dataset` reads with MINARI_DATASETS_PATH=DIR.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.data import Episode, file_sha256
from bench.errors import UserError

KINDS = ("minari", "robomimic")


@dataclass(frozen=True)
class DemoSource:
    kind: str  # one of KINDS
    path: Path
    obs_keys: tuple[str, ...] = ()  # robomimic: the observation keys concatenated, in order

    @property
    def label(self) -> str:
        return f"{self.kind}:{self.path}"


def parse_source(text: str, obs_keys: tuple[str, ...] = ()) -> DemoSource | None:
    """'' -> None (the suite's own demonstrations); 'minari:PATH' / 'robomimic:PATH' -> a DemoSource whose
    path exists; anything else is a UserError."""
    if not text:
        return None
    kind, sep, path = text.partition(":")
    if not sep or kind not in KINDS or not path:
        raise UserError(f"policy.demos={text!r}: expected minari:PATH or robomimic:PATH")
    p = Path(path).expanduser().resolve()
    if not p.exists():
        raise UserError(f"policy.demos={text!r}: {p} does not exist")
    if kind == "minari":
        p = minari_data_dir(p)
    elif not p.is_file():
        raise UserError(f"policy.demos={text!r}: {p} is not a file; a robomimic dataset is one HDF5 file")
    return DemoSource(kind, p, tuple(obs_keys))


def minari_data_dir(path: Path) -> Path:
    """A Minari dataset's data/ folder (the one with metadata.json), given it or the dataset's folder."""
    for candidate in (path, path / "data"):
        if (candidate / "metadata.json").is_file():
            return candidate
    raise UserError(f"policy.demos=minari:{path}: no Minari dataset there (no metadata.json in it or in its data/)")


_DIGESTS: dict[tuple, str] = {}


def path_sha256(path: Path) -> str:
    """SHA-256 of a file's or a folder's files' relative names and contents (sorted by name);
    remembered per (path, each file's size and mtime) within a process."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    stamp = (str(path),) + tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files)
    if stamp not in _DIGESTS:
        h = hashlib.sha256()
        for f in files:  # each file's name and its own SHA-256
            h.update(f"{f.relative_to(path) if f != path else f.name}\0{file_sha256(f)}\n".encode())
        _DIGESTS[stamp] = h.hexdigest()
    return _DIGESTS[stamp]


def identity(src: DemoSource) -> dict:
    """What names the demonstrations in cache keys and config hashes: the kind, the content's SHA-256 and
    (robomimic) the observation keys; never the path."""
    out = {"source": src.kind, "sha256": path_sha256(src.path)}
    if src.obs_keys:
        out["obs_keys"] = list(src.obs_keys)
    return out


def _require(module: str):
    """Import `module` (minari, h5py), or say in one line how to install it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise UserError(f"demonstration files need {module}: pip install 'diffrl-bench[datasets]'") from None


def read_source(src: DemoSource) -> list[Episode]:
    return read_minari(src.path) if src.kind == "minari" else read_robomimic(src.path, src.obs_keys)


def read_minari(data_dir: Path) -> list[Episode]:
    """Every episode of a local Minari dataset: observations (T, obs_dim) before each action, the last
    one (T + 1) kept apart as the final observation, actions (T, act_dim), rewards (T,)."""
    import gymnasium as gym

    minari = _require("minari")
    what = f"minari:{data_dir}"
    try:
        dataset = minari.MinariDataset(data_dir)
    except Exception as exc:
        raise UserError(f"{what}: not readable as a Minari dataset ({type(exc).__name__}: {exc})") from None
    for name, space in (("observation", dataset.observation_space), ("action", dataset.action_space)):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise UserError(f"{what}: its {name} space is {space}; a flat Box is needed")
    out = []
    try:
        for ep in dataset.iterate_episodes():
            infos = ep.infos if isinstance(ep.infos, dict) else {}
            success = bool(np.any(infos["success"])) if "success" in infos else False
            out.append(Episode(np.asarray(ep.observations[:-1], np.float64), np.asarray(ep.actions, np.float64),
                               np.asarray(ep.rewards, np.float64), bool(ep.terminations[-1]), success,
                               np.asarray(ep.observations[-1], np.float64)))
    except Exception as exc:
        raise UserError(f"{what}: an episode could not be read ({type(exc).__name__}: {exc})") from None
    return out


def read_robomimic(path: Path, obs_keys: tuple[str, ...]) -> list[Episode]:
    """Every data/demo_N of a robomimic HDF5 file, in N's order, its observation the concatenation of
    obs/<key> for obs_keys."""
    h5py = _require("h5py")
    what = f"robomimic:{path}"
    if not obs_keys:
        raise UserError(f"{what}: name the observation keys to concatenate, e.g. "
                        "--set policy.demo_obs_keys=object,robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise UserError(f"{what}: not readable as HDF5 ({exc})") from None
    with f:
        if "data" not in f or not any(k.startswith("demo_") for k in f["data"]):
            raise UserError(f"{what}: no data/demo_* groups (robomimic's layout)")
        names = sorted((k for k in f["data"] if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        out = []
        for name in names:
            g = f["data"][name]
            missing = [k for k in obs_keys if k not in g.get("obs", {})]
            if "actions" not in g or missing:
                raise UserError(f"{what}: data/{name} lacks {'actions' if 'actions' not in g else 'obs/' + missing[0]}")
            obs = np.concatenate([np.asarray(g["obs"][k], np.float64).reshape(len(g["actions"]), -1)
                                  for k in obs_keys], axis=1)
            acts = np.asarray(g["actions"], np.float64)
            rewards = np.asarray(g["rewards"], np.float64) if "rewards" in g else np.zeros(len(acts))
            dones = np.asarray(g["dones"]) if "dones" in g else np.zeros(len(acts))
            out.append(Episode(obs, acts, rewards, bool(dones[-1]), bool(dones[-1])))
    return out


def check_episodes(episodes: list[Episode], obs_dim: int, act_dim: int, what: str) -> None:
    """UserError (one line) unless every episode fits the task: observations (T, obs_dim), actions
    (T, act_dim) in [-1, 1], rewards (T,), all finite, T >= 1."""
    if not episodes:
        raise UserError(f"{what}: no episodes")
    for i, e in enumerate(episodes):
        where = f"{what}: episode {i}"
        if e.observations.ndim != 2 or e.observations.shape[1] != obs_dim:
            raise UserError(f"{where} has observations of shape {e.observations.shape}; the task's are "
                            f"(T, {obs_dim})")
        if e.actions.ndim != 2 or e.actions.shape[1] != act_dim:
            raise UserError(f"{where} has actions of shape {e.actions.shape}; the task's are (T, {act_dim})")
        if not len(e.actions) or len(e.observations) != len(e.actions) or len(e.rewards) != len(e.actions):
            raise UserError(f"{where}: {len(e.observations)} observations, {len(e.actions)} actions and "
                            f"{len(e.rewards)} rewards; one of each per step (at least one step) is needed")
        for name, arr in (("observations", e.observations), ("actions", e.actions), ("rewards", e.rewards)):
            if not np.isfinite(arr).all():
                raise UserError(f"{where} has non-finite {name}")
        if np.abs(e.actions).max() > 1.0 + 1e-6:
            raise UserError(f"{where} has actions up to {np.abs(e.actions).max():.3g} in magnitude; the "
                            "harness's actions lie in [-1, 1] on every suite (rescale them first)")


@contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def write_minari(episodes: list[Episode], root: Path, dataset_id: str, description: str) -> Path:
    """Write `episodes` as the Minari dataset `dataset_id` under `root` (HDF5 storage); -> its folder.
    Each episode's infos carry "success" (true from its last step when it succeeded); an episode that
    ended by the time limit is marked truncated at its last step, else terminated."""
    import gymnasium as gym

    minari = _require("minari")
    from minari.data_collector import EpisodeBuffer

    if any(e.final_observation is None for e in episodes):
        raise UserError("these demonstrations were cached before their final observations were kept; remove "
                        "their cache entry (bench demos prints its hash) and rerun to rebuild them")
    obs_dim, act_dim = episodes[0].observations.shape[1], episodes[0].actions.shape[1]
    buffers = []
    for i, e in enumerate(episodes):
        T = len(e)
        last = np.zeros(T, bool)
        last[-1] = True
        success = np.zeros(T + 1, bool)
        success[-1] = e.success
        buffers.append(EpisodeBuffer(id=i, observations=np.vstack([e.observations, e.final_observation[None]]),
                                     actions=e.actions, rewards=e.rewards,
                                     terminations=last & e.terminated, truncations=last & (not e.terminated),
                                     infos={"success": success}))
    target = root / dataset_id
    if target.exists():
        raise UserError(f"{target} exists; remove it or export to another directory")
    with _datasets_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari's notes that no env or eval env is named: none exists here
        minari.create_dataset_from_buffers(
            dataset_id, buffers, observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64),
            action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float64), algorithm_name="diffrl-bench demos",
            author="diffrl-bench", author_email="-", code_permalink="-", description=description,
            data_format="hdf5")
    return target
