"""Exported policies as a folder a model hub takes, beside each `.pt` file: `<stem>-<hash12>/` holding
`config.json` (everything but the tensors, each tensor named where it stood), `model.safetensors` (the
tensors, read without pickle) and `README.md` (a model card: what the policy is, the trial's provenance and
its final score). `load_policy` reads the folder as it reads the file: the same content, so the same
content hash, checked against the name the same way."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from bench.errors import UserError

TENSOR = "__tensor__"  # config.json's stand-in for a tensor: {"__tensor__": its name in model.safetensors}


def split_tensors(value: Any, tensors: dict[str, torch.Tensor], path: str = "") -> Any:
    """A blob -> the same with every tensor replaced by {TENSOR: name}, the tensors added to `tensors`
    under those names (their dotted path in the blob)."""
    if isinstance(value, torch.Tensor):
        tensors[path] = value.detach().cpu().contiguous().clone()  # safetensors refuses shared storage
        return {TENSOR: path}
    if isinstance(value, dict):
        return {k: split_tensors(v, tensors, f"{path}.{k}" if path else str(k)) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [split_tensors(v, tensors, f"{path}.{i}") for i, v in enumerate(value)]
    return value


def join_tensors(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """The inverse of split_tensors."""
    if isinstance(value, dict):
        if set(value) == {TENSOR}:
            return tensors[value[TENSOR]]
        return {k: join_tensors(v, tensors) for k, v in value.items()}
    if isinstance(value, list):
        return [join_tensors(v, tensors) for v in value]
    return value


def model_card(blob: dict[str, Any], name: str) -> str:
    """README.md of the folder: the policy, how to load it and the trial's provenance."""
    prov = blob["provenance"]
    final = prov.get("final_evaluation", {})
    what = f"{prov.get('method', 'the shared pretrained')} policy" if "method" in prov else "shared pretrained policy"
    lines = [f"# {name}", "", f"A {blob['family']} {what} for {prov.get('suite')}/{prov.get('task')} (seed "
             f"{prov.get('seed')}), exported by diffrl-bench.", "",
             "```python", "from bench import load_policy", f'policy = load_policy("{name}")  # this folder',
             "action = policy.act(observation)  # raw observations in, raw actions out", "```", ""]
    if final:
        lines += [f"Final evaluation: normalized score {final['normalized_score']:.2f}, success rate "
                  f"{final['success_rate']:.3f}, return {final['return_mean']:.3f} over {final['eval_episodes']} "
                  f"episodes at env step {final['env_steps']:,} (`bench eval --policy {name}` reproduces it).", ""]
    lines += ["## Provenance", "", "```json", json.dumps(prov, indent=2, sort_keys=True, default=str), "```", ""]
    return "\n".join(lines)


def save_folder(out_dir: Path, name: str, blob: dict[str, Any]) -> Path:
    """Write `blob` as the folder <out_dir>/<name>/ (atomic: built aside, then renamed) -> its path."""
    from safetensors.torch import save_file

    path = Path(out_dir) / name
    if path.exists():
        return path
    tmp = Path(out_dir) / f".{name}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        tensors: dict[str, torch.Tensor] = {}
        config = split_tensors(blob, tensors)
        save_file(tensors, str(tmp / "model.safetensors"))
        (tmp / "config.json").write_text(json.dumps(config, indent=1, sort_keys=True, default=str) + "\n")
        (tmp / "README.md").write_text(model_card(blob, name))
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk leaves no partial folder
    return path


def read_folder(path: Path) -> dict[str, Any]:
    """The blob a folder holds (never unpickled: JSON and safetensors); an unreadable folder is a UserError."""
    from safetensors.torch import load_file

    try:
        config = json.loads((Path(path) / "config.json").read_text())
        tensors = load_file(str(Path(path) / "model.safetensors"))
    except FileNotFoundError as exc:
        raise UserError(f"{path} is not an exported policy folder (no {Path(exc.filename).name})") from None
    except Exception as exc:
        raise UserError(f"{path} is not a readable exported policy folder ({type(exc).__name__}: it is truncated "
                        "or tampered with); nothing was loaded") from None
    return join_tensors(config, tensors)
