"""Trial checkpoints at evaluation points: everything the trial loop needs to continue bit for bit,
read back with `torch.load(weights_only=True)` (tensors and plain data only)."""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from bench.config import stable_hash
from bench.integrity import ChecksumError, load_tensors, save_tensors
from bench.suite import map_leaves, state_from_tensors, state_to_tensors

if TYPE_CHECKING:
    from bench.spec import TrialSpec


def checkpoint_path(spec: TrialSpec, chash: str) -> Path | None:
    if not spec.checkpoint_dir:
        return None
    key = stable_hash([spec.suite, spec.task, spec.method, spec.seed, spec.budget, chash], n=20)
    return Path(spec.checkpoint_dir) / f"{key}.pt"


def save_checkpoint(path: Path, method, ctx, records, next_eval, iteration, nfe_eval, wall_s, curve) -> None:
    """Everything the trial loop needs to continue bit for bit from this evaluation point; atomic, checksummed."""
    state = {"method": method.state_dict(), "generator": ctx.generator.get_state(),
             "counters": dict(vars(ctx.counters)), "records": records, "curve": curve, "next_eval": next_eval,
             "iteration": iteration, "nfe_eval": nfe_eval, "wall_s": wall_s, "nfe": ctx.policy.nfe,
             "rng": (torch.get_rng_state(), state_to_tensors(np.random.get_state()), random.getstate()),
             "training": state_to_tensors(ctx.training_state())}
    path.parent.mkdir(parents=True, exist_ok=True)
    # numpy scalars -> Python numbers: torch.load(weights_only=True) reads tensors, containers, scalars
    save_tensors(path, map_leaves(state, lambda v: v.item() if isinstance(v, np.generic) else v))


def load_checkpoint(path: Path, method, ctx) -> tuple[dict | None, str | None]:
    """-> (the checkpoint's state, restored into method and ctx; None when there is none) and, when one was
    there but is unusable (torn by a crash, damaged: its checksum fails, or written before checksums), why it
    was discarded. A discarded checkpoint is moved aside and the trial restarts."""
    if not path.exists():
        return None, None
    try:
        state = load_tensors(path, require=True)  # never unpickles objects
    except Exception as exc:
        aside = path.with_name(path.name + ".discarded")
        os.replace(path, aside)
        why = str(exc) if isinstance(exc, ChecksumError) else f"unreadable ({type(exc).__name__})"
        return None, f"{why}; moved to {aside.name}, the trial restarted"
    method.load_state_dict(state["method"])
    ctx.generator.set_state(state["generator"])
    vars(ctx.counters).update(state["counters"])
    ctx.policy.nfe = state["nfe"]
    torch.set_rng_state(state["rng"][0]), np.random.set_state(state_from_tensors(state["rng"][1]))
    random.setstate(state["rng"][2])
    return state, None
