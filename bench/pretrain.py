"""Behaviour cloning, cached by content hash and shared by every method that needs the same policy.

Cache layout (outside the repository, see bench.data.cache_dir):
  demos/<suite>/<task>/<hash>.npz (+ .json provenance), policies/<suite>/<task>/<hash>.pt
"""

from __future__ import annotations

import copy
import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from bench.config import apply_overrides, stable_hash
from bench.data import Normalizer, cache_dir, chunk_dataset, demo_quality, load_episodes, load_or_build, save_episodes
from bench.demofiles import DemoSource, check_episodes, identity, parse_source, read_source
from bench.integrity import load_tensors, save_tensors
from bench.policies.diffusion import DiffusionConfig, DiffusionPolicy
from bench.policies.flow import FlowConfig, FlowPolicy
from bench.policies.gaussian import GaussianConfig, GaussianPolicy
from bench.progress import Ticker, note
from bench.seeding import derive_seed

FAMILY_NAMES = ("diffusion", "gaussian", "flow")  # the policy families (FAMILIES below maps them to classes)


def bc_steps_field(family: str) -> str:
    """The PretrainConfig field that sets `family`'s own recipe length."""
    return f"{family}_bc_steps"


@dataclass(frozen=True)
class PretrainConfig:
    """Behaviour cloning: a fixed recipe, DPPO's pretraining values (docs/reference/pretraining.md).

    The budget's `pretrain_steps` gradient steps are always run (no early stopping by default): a
    held-out loss is the wrong signal for a policy's success. lr warms up linearly from lr_min over
    warmup_steps, then stays (`constant`, so that the weights at step s of a longer run are the recipe
    of s steps: the convergence curves' snapshots) or decays to lr_min at the last step (`cosine`,
    DPPO's). The EMA copy is updated every ema_every steps from step ema_start on (a plain copy of the
    weights before); the policy ends with the EMA weights."""

    lr: float = 1e-3  # AdamW
    lr_min: float = 1e-4
    lr_schedule: Literal["constant", "cosine"] = "constant"
    warmup_steps: int = 100
    batch_size: int = 128
    weight_decay: float = 1e-6
    ema: float = 0.995
    ema_every: int = 10
    ema_start: int = 2_000
    holdout: float = 0.0  # fraction of demo episodes held out (for the held-out loss, and early stopping)
    # demonstrations from a file instead of the suite's own (bench.demofiles): "" | minari:DIR | robomimic:FILE,
    # and for robomimic the observation keys concatenated (default: the suite's Suite.robomimic_obs_keys)
    demos: str = ""
    demo_obs_keys: tuple[str, ...] = ()
    # Early stopping (off by default): every check_every steps the EMA policy's held-out loss is measured
    # (fixed noise); training stops after `patience` checks without a relative improvement of min_delta,
    # keeping the best EMA weights. pretrain_steps is then the cap.
    early_stopping: bool = False
    check_every: int = 1000
    patience: int = 3
    min_delta: float = 0.01
    # The fit's length per family, in gradient steps (0: the budget's `pretrain_steps`): each family's recipe
    # sits where its own curve levels off (docs/reference/pretraining.md).
    diffusion_bc_steps: int = 0
    gaussian_bc_steps: int = 0
    flow_bc_steps: int = 0
    # Every seed of a (task, family) fine-tunes seed 0's start, as DPPO fine-tunes its seeds from one
    # pretrained checkpoint; off: each trial seed fits its own start.
    shared_start: bool = False

    RANGES: ClassVar[dict[str, tuple[int, int]]] = {bc_steps_field(f): (0, 10**8) for f in FAMILY_NAMES}

    def bc_steps(self, family: str, budget_steps: int) -> int:
        """The gradient steps `family`'s fit runs: its own recipe length, else the budget's."""
        return getattr(self, bc_steps_field(family), 0) or budget_steps


def bc_lr(cfg: PretrainConfig, step: int, steps: int) -> float:
    """The learning rate of BC step `step` (0-based) of `steps`."""
    if step < cfg.warmup_steps:
        return cfg.lr_min + (cfg.lr - cfg.lr_min) * step / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return cfg.lr
    done = (step - cfg.warmup_steps) / max(steps - cfg.warmup_steps, 1)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * done))


@dataclass(frozen=True)
class ChunkConfig:
    """Action-chunk override for every method alike (None = the suite's EnvSpec value)."""

    horizon_steps: int | None = None  # Ta predicted
    act_steps: int | None = None  # executed per env step
    cond_steps: int | None = None  # To: observation history length

    def apply(self, env_spec):
        return replace(env_spec, horizon_steps=self.horizon_steps or env_spec.horizon_steps,
                       act_steps=self.act_steps or env_spec.act_steps,
                       cond_steps=self.cond_steps or env_spec.cond_steps)


@dataclass(frozen=True)
class PolicySettings:
    """Everything that shapes a pretrained policy; suites and `--set policy.x=v` override fields."""

    diffusion: DiffusionConfig = DiffusionConfig()
    gaussian: GaussianConfig = GaussianConfig()
    pretrain: PretrainConfig = PretrainConfig()
    chunk: ChunkConfig = ChunkConfig()
    flow: FlowConfig = FlowConfig()

    # settings added after results were first published: left out of hashes (and metadata) while at
    # their defaults, so existing cache keys, config hashes and reference tables stay valid
    LATER_DEFAULTS: ClassVar[dict[tuple[str, str], Any]] = {
        ("diffusion", "precision"): "fp32", ("pretrain", "demos"): "", ("pretrain", "demo_obs_keys"): (),
        ("pretrain", "shared_start"): False, **{("pretrain", bc_steps_field(f)): 0 for f in FAMILY_NAMES}}
    # parts added with a family that only that family reads: in the key of its own family's policies only
    FAMILY_PARTS: ClassVar[dict[str, str]] = {"flow": "flow"}

    def as_key(self, family: str | None = None, policy: bool = False) -> dict[str, Any]:
        """asdict() for hashing and metadata: later-added settings appear only when not at their default,
        a family's own part (`flow`) and its own recipe length only for that family. `policy`: the
        pretrained policy's cache key, which holds the steps and seed these settings resolve to instead
        of the settings that choose them (so a shared start is the seed-0 trial's own cached start)."""
        d = asdict(self)
        for other in FAMILY_NAMES:
            if other != family or policy:
                del d["pretrain"][bc_steps_field(other)]
        if policy:
            del d["pretrain"]["shared_start"]
        for (part, name), default in self.LATER_DEFAULTS.items():
            if name in d[part] and d[part][name] == default:
                del d[part][name]
        if self.pretrain.demos:  # a demonstration file is named by its content, not its path
            d["pretrain"]["demos"] = demo_identity(self.pretrain)
            d["pretrain"].pop("demo_obs_keys", None)
        for part, owner in self.FAMILY_PARTS.items():
            if family != owner:
                del d[part]
        return d

    def with_overrides(self, overrides: dict[str, Any]) -> PolicySettings:
        parts = {}
        for f in fields(self):
            sub = getattr(self, f.name)
            mine = {k: v for k, v in overrides.items() if k in {g.name for g in fields(sub)}}
            parts[f.name] = apply_overrides(sub, mine, prefix="policy.")
        known = {g.name for f in fields(self) for g in fields(getattr(self, f.name))}
        unknown = sorted(set(overrides) - known)
        if unknown:
            from bench.errors import UserError

            raise UserError(f"unknown policy setting {unknown[0]!r}; accepted: {', '.join(sorted(known))}")
        return PolicySettings(**parts)


# policy family -> (its config class, its policy class); PolicySettings has one field per family
FAMILIES: dict[str, tuple[type, type]] = {"diffusion": (DiffusionConfig, DiffusionPolicy),
                                          "gaussian": (GaussianConfig, GaussianPolicy),
                                          "flow": (FlowConfig, FlowPolicy)}
assert tuple(FAMILIES) == FAMILY_NAMES


def build_policy(family: str, settings: PolicySettings, spec) -> torch.nn.Module:
    dims = (spec.obs_dim, spec.act_dim, spec.horizon_steps, spec.act_steps)
    return FAMILIES[family][1](getattr(settings, family), *dims)


def demo_source(cfg: PretrainConfig, suite=None, task: str = "") -> DemoSource | None:
    """The demonstration file `cfg` names (None: the suite's own demonstrations); robomimic's observation
    keys default to the suite's own for the task."""
    keys = cfg.demo_obs_keys
    if not keys and suite is not None and cfg.demos.startswith("robomimic:"):
        keys = tuple(suite.robomimic_obs_keys(task))
    return parse_source(cfg.demos, keys)


def demo_identity(cfg: PretrainConfig) -> dict:
    return identity(demo_source(cfg))


def demo_entry(suite, task: str, n_episodes: int, cfg: PretrainConfig | None = None) -> tuple[dict, str, Path]:
    """-> (provenance, content key, cache path) of (suite, task)'s demos; builds nothing. With a file
    named by `cfg.demos` the demos are all of its episodes, keyed by its content (bench.demofiles)."""
    src = demo_source(cfg, suite, task) if cfg is not None else None
    if src is None:
        seed = derive_seed(suite.name, task, "demos")
        prov = {"suite": suite.name, "task": task, "episodes": n_episodes, "seed": seed,
                **suite.demo_provenance(task)}
    else:
        prov = {"suite": suite.name, "task": task, "episodes": "all of the file's", **identity(src)}
    key = stable_hash(prov)
    return prov, key, cache_dir() / "demos" / suite.name / task / f"{key}.npz"


_CHECKED: dict[tuple, int] = {}


def _read_checked(suite, task: str, src: DemoSource) -> list:
    """The episodes of a demonstration file, checked against (suite, task) (a UserError names what does not fit)."""
    episodes = read_source(src)
    check_episodes(episodes, suite.spec(task).obs_dim, suite.spec(task).act_dim, src.label)
    return episodes


def check_demo_file(suite, task: str, cfg: PretrainConfig) -> int:
    """Read and check the demonstration file `cfg.demos` against (suite, task) before any work -> its number
    of episodes; once per file content and task in a process."""
    src = demo_source(cfg, suite, task)
    key = (suite.name, task, stable_hash(identity(src)))
    if key not in _CHECKED:
        _CHECKED[key] = len(_read_checked(suite, task, src))
    return _CHECKED[key]


def pretrained_entry(suite, task: str, spec, family: str, settings: PolicySettings, steps: int, n_demos: int,
                     seed: int, device: str = "cpu") -> tuple[str, Path]:
    """-> (cache key, cache path) of the pretrained policy `pretrain` returns for these arguments;
    builds nothing (`bench run --dry-run` tells cached entries from ones to build)."""
    key_obj = {"suite": suite.name, "task": task, "demos": demo_entry(suite, task, n_demos, settings.pretrain)[1],
               "family": family, "steps": steps, "seed": seed, "spec": asdict(spec),
               "settings": settings.as_key(family, policy=True)}
    if device != "cpu":
        key_obj["device"] = torch.device(device).type
    key = stable_hash(key_obj)
    return key, cache_dir() / "policies" / suite.name / task / f"{family}-{key}.pt"


def get_demos(suite, task: str, n_episodes: int, cfg: PretrainConfig | None = None):
    """Demos for (suite, task), deterministic and shared by every seed and method; cached. `cfg.demos`
    may name a file whose episodes replace the suite's own (read, checked against the task, cached)."""
    prov, key, path = demo_entry(suite, task, n_episodes, cfg)
    src = demo_source(cfg, suite, task) if cfg is not None else None

    def build(p):
        episodes = suite.demos(task, n_episodes, prov["seed"]) if src is None else _read_checked(suite, task, src)
        save_episodes(p, episodes, {**prov, **({"path": str(src.path)} if src else {}),
                                    "quality": demo_quality(episodes)})

    return load_or_build(path, load_episodes, build, f"{suite.name}/{task} demonstrations"), key


def pretrain(suite, task: str, spec, family: str, settings: PolicySettings, steps: int, n_demos: int,
             seed: int, device: str = "cpu") -> tuple[torch.nn.Module, Normalizer, dict, float]:
    """BC-pretrained policy (EMA weights), its normalizer, its info, and the seconds this call spent
    building it (0 when it came from the cache). The
    policy's network is fitted on `device`; what is cached and returned lives on the CPU (a GPU-fitted
    policy is cached under its own key: its weights differ from the CPU fit's in the last bits)."""
    episodes, demo_key = get_demos(suite, task, n_demos, settings.pretrain)
    key, path = pretrained_entry(suite, task, spec, family, settings, steps, n_demos, seed, device)
    policy, normalizer = initial_policy(episodes, spec, family, settings, seed)

    def load(p):  # tensors and plain data only (never unpickles objects); raises on a damaged file
        blob = load_tensors(p)  # its checksum verified (entries written before checksums are read as they are)
        policy.load_state_dict(blob["policy"])
        normalizer.load_state_dict(blob["normalizer"])
        return blob["info"]

    what = f"{suite.name}/{task} pretrained {family} policy"
    built: list[float] = []  # the seconds of a build by this call

    def build(p):
        t0 = time.perf_counter()
        policy.to_device(device)
        info = _fit(policy, normalizer, episodes, spec, settings.pretrain, steps, seed,
                    f"{suite.name}/{task} {family} policy (seed {seed})")
        policy.to_device("cpu")
        built.append(time.perf_counter() - t0)  # a timing: kept out of the (deterministic) cache entry
        info["device"] = torch.device(device).type
        info.update(cache_key=key, demo_key=demo_key, demo_quality=demo_quality(episodes))
        save_tensors(p, {"policy": policy.state_dict(), "normalizer": normalizer.state_dict(), "info": info})

    info = dict(load_or_build(path, load, build, what))
    info["weights_sha256"] = weights_sha256(policy)  # what a start depends on, told apart across machines
    return policy, normalizer, info, (built[0] if built else 0.0)


def initial_policy(episodes, spec, family: str, settings: PolicySettings, seed: int):
    """-> (the untrained policy, the demos' normalizer) behaviour cloning starts from."""
    with torch.random.fork_rng():  # initial weights depend on the pretraining seed only, never on the caller
        torch.manual_seed(seed)
        policy = build_policy(family, settings, spec)
    return policy, Normalizer.from_episodes(episodes).tile(spec.cond_steps)


def bc_curve(suite, task: str, spec, family: str, settings: PolicySettings, steps: int, n_demos: int, seed: int,
             every: int, score: Callable[[int, torch.nn.Module, Normalizer], None]) -> None:
    """Behaviour cloning exactly as `pretrain` runs it with these arguments, `score(step, ema weights,
    normalizer)` called every `every` steps; nothing is cached. With the constant learning rate after
    warm-up, the weights at step s are those `pretrain` gives for s steps."""
    episodes, _ = get_demos(suite, task, n_demos, settings.pretrain)
    policy, normalizer = initial_policy(episodes, spec, family, settings, seed)
    _fit(policy, normalizer, episodes, spec, settings.pretrain, steps, seed, f"{suite.name}/{task} {family} curve",
         snapshot=lambda step, ema: score(step, ema, normalizer), snapshot_every=every)


def weights_sha256(net: torch.nn.Module) -> str:
    """SHA-256 of a network's parameters and buffers (names, shapes, dtypes and bytes, in state-dict
    order): equal for bit-identical weights whatever file format holds them."""
    h = hashlib.sha256()
    for name, t in net.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _fit(policy, normalizer, episodes, spec, cfg: PretrainConfig, steps: int, seed: int, what: str = "",
         snapshot: Callable[[int, torch.nn.Module], None] | None = None, snapshot_every: int = 0) -> dict:
    """Behaviour cloning for `steps` gradient steps (at most, with early stopping); the policy ends with
    the kept EMA weights. `snapshot(step, ema)` is called every `snapshot_every` steps (the convergence
    curves). -> info (steps run, kept step, losses)."""
    gen = torch.Generator().manual_seed(seed)
    train_eps, hold_eps = split_demos(episodes, cfg.holdout, seed)
    obs, chunks = demo_tensors(train_eps, spec, normalizer)
    held = demo_tensors(hold_eps, spec, normalizer) if hold_eps else None
    # foreach: the same arithmetic as the per-tensor loop, bit for bit, in fewer kernel calls
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    ema = copy.deepcopy(policy)
    policy.train()
    best = (math.inf, 0, None)  # (held-out loss, step, EMA state)
    checks_without_gain, step = 0, 0
    unit = "BC steps (the cap; early stopping may end it)" if cfg.early_stopping and held else "BC steps"
    ticker, detail = Ticker(f"pretraining {what}", steps, unit), ""
    while step < steps:
        for g in opt.param_groups:
            g["lr"] = bc_lr(cfg, step, steps)
        idx = torch.randint(0, len(obs), (min(cfg.batch_size, len(obs)),), generator=gen)
        loss = policy.bc_loss(obs[idx], chunks[idx], gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step < cfg.ema_start or step % cfg.ema_every == 0:
            with torch.no_grad():  # before ema_start the EMA is a copy of the weights (DPPO's)
                for pe, p in zip(ema.parameters(), policy.parameters()):
                    if step < cfg.ema_start:
                        pe.copy_(p)
                    else:
                        pe.lerp_(p, 1 - cfg.ema)
        if snapshot is not None and snapshot_every and step % snapshot_every == 0:
            snapshot(step, ema)
        if cfg.early_stopping and held is not None and step % cfg.check_every == 0 and step < steps:
            h = _eval_loss(ema, *held, seed)
            if h < best[0] * (1 - cfg.min_delta):
                best, checks_without_gain = (h, step, copy.deepcopy(ema.state_dict())), 0
            else:
                checks_without_gain += 1
                if checks_without_gain >= cfg.patience:
                    break
            detail = f"held-out loss {h:.4f}, best {best[0]:.4f} at step {best[1]:,}"
        ticker.tick(step, detail)
    kept_loss, kept_step = (_eval_loss(ema, *held, seed) if held is not None else math.inf), step
    if best[2] is not None and best[0] < kept_loss:
        ema.load_state_dict(best[2])
        kept_loss, kept_step = best[0], best[1]
    policy.load_state_dict(ema.state_dict())
    policy.nfe = 0
    note(f"pretraining {what}: {'stopped early at' if step < steps else 'ran'} {step:,} BC steps "
         f"in {time.perf_counter() - ticker.t0:.0f} s, kept the EMA weights of step {kept_step:,}")
    info = {"bc_steps": step, "bc_steps_cap": steps, "kept_step": kept_step, "stopped_early": step < steps,
            "train_loss": float(_eval_loss(policy, obs, chunks, seed))}
    if held is not None:
        info["heldout_loss"] = kept_loss  # measured on these very weights with the same fixed noise
    policy.nfe = 0
    return info


def split_demos(episodes: list, holdout: float, seed: int) -> tuple[list, list]:
    """-> (training episodes, held-out episodes): the split behaviour cloning uses for `seed` (the
    trial's pretraining seed); methods that train on demonstrations use the same training part."""
    n_hold = int(len(episodes) * holdout)
    order = np.random.default_rng(seed).permutation(len(episodes))
    return [episodes[i] for i in order[n_hold:]], [episodes[i] for i in order[:n_hold]]


def demo_tensors(episodes, spec, normalizer):
    """Normalized (obs (N, obs_dim), chunks (N, Ta, Da)) of demo episodes for the policy-facing spec."""
    obs, chunks = chunk_dataset(episodes, spec.horizon_steps, spec.cond_steps, spec.act_steps)
    return normalizer.obs(torch.as_tensor(obs)), normalizer.act(torch.as_tensor(chunks))


@torch.no_grad()
def _eval_loss(policy, obs, chunks, seed: int, n_rep: int = 4) -> float:
    gen = torch.Generator().manual_seed(seed + 1)
    return float(np.mean([policy.bc_loss(obs, chunks, gen).item() for _ in range(n_rep)]))
