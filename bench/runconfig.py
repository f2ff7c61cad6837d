"""`bench run --config FILE`: a sweep written down in a TOML file instead of flags. Its keys are the flags'
names (`suite`, `tasks`, `methods`, `seeds`, `budget`, `results`, `workers`, `scheduler`, `threads`,
`device`, `log`), a `[set]` table of overrides (`"grpo.actor_lr" = 1e-5`, `"policy.denoising_steps" =
10`), the same keys `--set` takes, and a `[sweep]` table of lists (`"grpo.actor_lr" = [1e-5, 3e-5]`), as
`--sweep` takes. A flag given on the command line wins over the file; `--set` items
from the command line come after the file's (the later of two equal keys wins).

    suite = "metaworld"
    methods = ["grpo", "dppo"]
    seeds = 3
    [set]
    "grpo.actor_lr" = 1e-5
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from bench.errors import UserError

# flag -> (type, default); None: required, or given a default later by the command itself
RUN_KEYS: dict[str, tuple[type | tuple[type, ...], Any]] = {
    "suite": (str, None), "tasks": ((str, list), None), "methods": ((str, list), None), "seeds": (int, None),
    "budget": (str, "quick"), "results": (str, "results"), "workers": (int, None), "scheduler": (str, "ray"),
    "threads": (int, 1), "device": (str, "auto"), "log": (list, []), "set": (dict, {}), "sweep": (dict, {}),
}


def read_run_config(path: str) -> dict[str, Any]:
    """A TOML file -> {flag: value} with lists joined as the flags write them ("a,b") and `set` as the
    "KEY=VALUE" items --set takes. Unreadable files, unknown keys and wrong types are one-line UserErrors."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as exc:
        raise UserError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"--config {path}: not valid TOML ({str(exc).splitlines()[0]})") from None
    unknown = sorted(set(data) - set(RUN_KEYS))
    if unknown:
        raise UserError(f"--config {path}: unknown key {unknown[0]!r}; the keys are {', '.join(RUN_KEYS)}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        kind = RUN_KEYS[key][0]
        if not isinstance(value, kind) or isinstance(value, bool) and kind is int:
            names = " or ".join(t.__name__ for t in (kind if isinstance(kind, tuple) else (kind,)))
            raise UserError(f"--config {path}: {key} must be a {names}, got {value!r}")
        if key in ("set", "sweep"):  # a sweep's values: a list (or one comma-separated string)
            out[key] = [f"{k}={_text(v)}" for k, v in value.items()]
        elif key == "log":
            out[key] = [str(v) for v in value]
        else:
            out[key] = ",".join(map(str, value)) if isinstance(value, list) else value
    return out


def _text(value: Any) -> str:
    """A TOML value as a --set value: true / false, numbers as written, lists comma-joined."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(_text(v) for v in value)
    return str(value)


def merge_run_args(args, config: dict[str, Any]) -> None:
    """Fill `args` (bench run's parsed flags, None where not given) from the file, then the defaults;
    --set and --log items from the command line follow the file's."""
    for key, (_, default) in RUN_KEYS.items():
        dest = {"set": "sets", "sweep": "sweeps"}.get(key, key)
        given = getattr(args, dest)
        if key in ("set", "log", "sweep"):
            setattr(args, dest, list(config.get(key, [])) + list(given or []))
        elif given is None:
            setattr(args, dest, config.get(key, default))
    for key in ("suite", "methods"):
        if getattr(args, key) is None:
            raise UserError(f"bench run needs --{key} (or `{key} = ...` in a --config file)")


def effective_line(args) -> str:
    """The sweep as it will run, one line (printed before it starts)."""
    parts = [f"{k}={getattr(args, k)}" for k in ("suite", "tasks", "methods", "seeds", "budget", "results")
             if getattr(args, k) is not None]
    parts += [f"set {s}" for s in args.sets] + [f"sweep {s}" for s in args.sweeps]
    return "config: " + ", ".join(parts)


def expand_sweeps(items: list[str]) -> list[dict[str, str]]:
    """--sweep KEY=a,b,c items -> every combination (the grid), each a {KEY: value} of --set items; [{}]
    without sweeps. A malformed item is a UserError."""
    import itertools

    axes = {}
    for item in items:
        key, eq, values = item.partition("=")
        choices = [v.strip() for v in values.split(",") if v.strip()]
        if not eq or not key.strip() or not choices:
            raise UserError(f"--sweep {item!r}: write KEY=a,b,c (a --set key and its values)")
        if key.strip() in axes:
            raise UserError(f"--sweep {key.strip()} is given twice; put all its values in one --sweep")
        axes[key.strip()] = list(dict.fromkeys(choices))
    return [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]
