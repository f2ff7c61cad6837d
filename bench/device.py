"""Where a trial's networks run: `--device` resolution and moving a method's networks."""

from __future__ import annotations

import torch

from bench.errors import UserError


def resolve_device(name: str, local: bool = True) -> str:
    """'auto' -> 'cuda' when torch sees a GPU, else 'cpu'. Anything else must be a cpu or cuda device
    that torch can use here (UserError otherwise). local=False (a remote cluster's workers decide)
    checks only the name and leaves 'auto' as it is."""
    if name == "auto":
        return name if not local else "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise UserError(f"unknown device {name!r}; accepted: auto, cpu, cuda, cuda:N") from None
    if local and dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {name!r} requested but torch sees no CUDA GPU here; use --device cpu or auto")
    if dev.type not in ("cpu", "cuda"):
        raise UserError(f"unsupported device {name!r}; accepted: auto, cpu, cuda, cuda:N")
    return name


def move_nets(method, device: str) -> None:
    """Put every network the method declares (`Method.networks()`) on `device`: policies move only their
    networks (see DiffusionPolicy.to_device), critics and frozen copies move whole. Optimizers keep
    working: .to() swaps parameter data in place."""
    for v in method.networks().values():
        if hasattr(v, "to_device"):
            v.to_device(device)
        elif isinstance(v, torch.nn.Module):
            v.to(device)
