"""Fine-tuned policies you can keep: `<results>/policies/<run>-<sha12>.pt`, one per finished trial (and
one per shared pretrained checkpoint), and `load_policy(path)` to use one outside the harness.

A file holds plain tensors and data only (read with `torch.load(weights_only=True)`, which never
unpickles objects): the policy family, its network config, the policy-facing dims, the weights, the
evaluation sampler (and DPPO's frozen early-step network), the normalizer, the raw env spec (action
chunk, observation history) and the trial's provenance. Names carry the first 12 hex digits of the
content's SHA-256 (`bench.integrity.content_sha256`), also stored in the file, which loading checks."""

from __future__ import annotations

import io
import os
from collections import deque
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from bench.data import Normalizer
from bench.errors import UserError
from bench.integrity import CHECKSUM_KEY, ChecksumError, content_sha256, verified
from bench.policies.diffusion import SamplerConfig

FORMAT = 1


@dataclass
class EvalParts:
    """How a method's policy acts in evaluation: the diffusion sampler (None for Gaussian and flow policies,
    which act through their own `sample`); for DPPO, the frozen pretrained network that runs the first
    n_frozen denoising steps; for DSRL, the noise policy that chooses each chain's initial noise
    (a `bench.policies.sac.NoiseSteer`)."""

    sampler: SamplerConfig | None
    frozen: torch.nn.Module | None = None
    n_frozen: int = 0
    steer: torch.nn.Module | None = None  # DSRL: obs -> the initial noise of the (frozen) sampler


def act_with(policy, parts: EvalParts, obs: torch.Tensor, generator: torch.Generator | None,
             deterministic: bool = True) -> torch.Tensor:
    """Evaluation action chunks (B, Ta, Da), normalized, for normalized obs (B, obs_dim): the one code path
    behind `Method.act` and exported policies, so a reloaded policy draws exactly the same actions."""
    noise = {} if parts.steer is None else {"init_noise": parts.steer(obs)}
    if parts.sampler is not None:
        return policy.sample(obs, parts.sampler, train=False, generator=generator, frozen=parts.frozen,
                             n_frozen=parts.n_frozen, **noise).actions
    return policy.sample(obs, generator, deterministic, **noise)[0]


def _typed(cls, d: dict[str, Any]):
    """A config dataclass from its asdict() (lists back to tuples)."""
    return cls(**{f.name: tuple(d[f.name]) if isinstance(d[f.name], list) else d[f.name] for f in fields(cls)
                  if f.name in d})


def policy_blob(family: str, policy, normalizer: Normalizer, parts: EvalParts, policy_spec, env_spec,
                deterministic: bool, provenance: dict[str, Any]) -> dict[str, Any]:
    """policy_spec: the policy-facing EnvSpec (observation history stacked), env_spec: the env's own (stored
    under the key "raw_spec" of format 1)."""
    return {"format": FORMAT, "family": family, "config": asdict(policy.cfg),
            "dims": [policy_spec.obs_dim, policy_spec.act_dim, policy_spec.horizon_steps, policy_spec.act_steps],
            "weights": policy.state_dict(), "normalizer": normalizer.state_dict(),
            "sampler": None if parts.sampler is None else asdict(parts.sampler),
            "frozen": None if parts.frozen is None else parts.frozen.state_dict(), "n_frozen": parts.n_frozen,
            **({} if parts.steer is None else {"steer": {"spec": parts.steer.spec,
                                                         "weights": parts.steer.state_dict()}}),
            "deterministic": deterministic, "raw_spec": asdict(env_spec), "provenance": provenance}


def save_blob(out_dir: Path, stem: str, blob: dict[str, Any]) -> str:
    """Write `blob` as <out_dir>/<stem>-<hash12>.pt, hash12 its content hash (atomic), and the same as a
    model-hub folder <stem>-<hash12>/ (bench.hub) -> the file's name."""
    from bench.hub import save_folder

    digest = content_sha256(blob)
    blob = {**blob, CHECKSUM_KEY: digest}  # checked on every read, whatever the file is named
    buf = io.BytesIO()
    torch.save(blob, buf)
    data = buf.getvalue()
    name = f"{stem}-{digest[:12]}.pt"
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    if not path.exists():
        tmp = out_dir / f".{name}.{os.getpid()}.tmp"
        try:
            tmp.write_bytes(data)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)  # a full disk leaves no partial file
    save_folder(out_dir, name.removesuffix(".pt"), blob)
    return name


def read_blob(path: Path) -> dict[str, Any]:
    """The contents of an exported `.pt` file or model-hub folder; anything but an intact exported policy is
    a UserError (one line)."""
    try:
        if Path(path).is_dir():
            from bench.hub import read_folder

            blob = read_folder(Path(path))
        else:
            blob = torch.load(Path(path), weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise UserError(f"no policy file {path}") from None
    except UserError:
        raise
    except Exception as exc:
        raise UserError(f"{path} is not a readable exported policy ({type(exc).__name__}: it is truncated, "
                        "tampered with or holds more than tensors and plain data); nothing was loaded") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise UserError(f"{path} is not an exported policy of format {FORMAT}")
    try:
        blob = verified(blob, Path(path).name)
    except ChecksumError:
        raise UserError(f"{path} does not match the checksum written with it: it was modified after export; "
                        "nothing was loaded") from None
    stem_hash = (Path(path).name if Path(path).is_dir() else Path(path).stem).rpartition("-")[2]
    if len(stem_hash) == 12 and content_sha256(blob)[:12] != stem_hash:
        raise UserError(f"{path} does not match the content hash in its name: it was modified after export")
    return blob


class LoadedPolicy:
    """An exported policy. `act(obs)` takes raw simulator observations, (obs_dim,) or (B, obs_dim), and
    returns raw actions, (act_dim,) or (B, act_dim): it normalizes, keeps the last To observations per
    env (To copies of the first after `reset`) and executes each sampled chunk's act_steps actions one
    per call before sampling the next. `act_chunk(obs)` is the harness's view: normalized policy-facing
    observations in, normalized chunks out. Randomness comes from `generator` (reseed with `seed`)."""

    def __init__(self, blob: dict[str, Any]):
        from bench.pretrain import FAMILIES, PolicySettings, build_policy
        from bench.suite import EnvSpec

        self.blob, self.family = blob, blob["family"]
        self.provenance = dict(blob["provenance"])
        raw = {k: tuple(v) if isinstance(v, list) else v for k, v in blob["raw_spec"].items()}
        self.env_spec = EnvSpec(**raw)
        cfg = _typed(FAMILIES[self.family][0], blob["config"])
        settings = PolicySettings(**{self.family: cfg})
        obs_dim, act_dim, horizon, act_steps = blob["dims"]
        dims = SimpleNamespace(obs_dim=obs_dim, act_dim=act_dim, horizon_steps=horizon, act_steps=act_steps)
        self.policy = build_policy(self.family, settings, dims)
        self.policy.load_state_dict(blob["weights"])
        self.policy.eval()
        frozen = None
        if blob["frozen"] is not None:
            frozen = self.policy.frozen_copy()
            frozen.load_state_dict(blob["frozen"])
        sampler = None if blob["sampler"] is None else _typed(SamplerConfig, blob["sampler"])
        steer = None
        if blob.get("steer") is not None:
            from bench.policies.sac import NoiseSteer

            steer = NoiseSteer.from_spec(blob["steer"]["spec"])
            steer.load_state_dict(blob["steer"]["weights"])
            steer.eval()
        self.parts = EvalParts(sampler, frozen, int(blob["n_frozen"]), steer)
        n_obs, n_act = len(blob["normalizer"]["obs_low"]), len(blob["normalizer"]["act_low"])
        self.normalizer = Normalizer(np.zeros(n_obs), np.ones(n_obs), np.zeros(n_act), np.ones(n_act))
        self.normalizer.load_state_dict(blob["normalizer"])
        self.deterministic = bool(blob["deterministic"])
        self.generator = torch.Generator().manual_seed(0)
        self._hist: list[deque | None] = []
        self._queue: list[deque] = []

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    @torch.inference_mode()
    def act_chunk(self, obs: torch.Tensor) -> torch.Tensor:
        return act_with(self.policy, self.parts, obs, self.generator, self.deterministic)

    def reset(self, mask=None) -> None:
        """Forget observation history and queued actions (call at every episode start): of every env, or
        of the envs where `mask` (B,) is true; their next observation starts a new episode."""
        if mask is None:
            self._hist, self._queue = [], []
            return
        for i in np.flatnonzero(np.asarray(mask, bool)):
            if i < len(self._queue):
                self._queue[i].clear()
                self._hist[i] = None

    def act(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        single = obs.ndim == 1
        obs = obs[None] if single else obs
        B, To = len(obs), self.env_spec.cond_steps
        fresh = len(self._hist) != B
        if fresh:  # an episode starts with To copies of its first observation (as ObsHistory)
            self._hist = [deque([o] * To, maxlen=To) for o in obs]
            self._queue = [deque() for _ in range(B)]
        need = [i for i in range(B) if not self._queue[i]]
        for i in need if not fresh else ():  # the history holds decision-point observations only
            if self._hist[i] is None:  # reset: a new episode in env i
                self._hist[i] = deque([obs[i]] * To, maxlen=To)
            else:
                self._hist[i].append(obs[i])
        if need:
            stacked = np.stack([np.concatenate(list(self._hist[i])) for i in need])
            norm = self.normalizer.obs(torch.as_tensor(stacked, dtype=torch.float32))
            chunk = self.normalizer.unact(self.act_chunk(norm)[:, : self.env_spec.act_steps]).double().numpy()
            for i, c in zip(need, chunk):
                self._queue[i].extend(c)
        out = np.stack([q.popleft() for q in self._queue])
        return out[0] if single else out


def load_policy(path: str | Path) -> LoadedPolicy:
    """An exported policy from `<results>/policies/` (see LoadedPolicy); one that cannot be built (a field
    missing or of the wrong kind, weights of other shapes) is a UserError."""
    blob = read_blob(Path(path))
    try:
        return LoadedPolicy(blob)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        raise UserError(f"{path} is not a valid exported policy ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0][:200] if str(exc) else 'a field is missing or wrong'}); "
                        "nothing was loaded") from None
