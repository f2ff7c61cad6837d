"""The ranges a config's values must lie in, checked before any work (one line, exit 2): what a method
declares in `config_ranges` first, then the harness's conventions by field name, so that a method, a
policy family or a plug-in gets them without writing them down:

- every float that defaults to a finite number stays finite (no nan, inf);
- learning rates (`lr`, `*_lr`, `lr_*`) lie in (0, 1]; discounts (`gamma*`) in (0, 1];
- fractions (`gae_lambda`, `tau`, `*_ratio`, `*_fraction`, `quasi_p`, `flash_compress`) in [0, 1];
- coefficients, clips, stds and weight decays (`*_coef`, `clip*`, `*_clip`, `*std*`, `sigma`, `*weight_decay`)
  are >= 0;
- counts and sizes (`n_*`, `*_size`, `*_steps`, `*_epochs`, `*_batch`, `candidates`, `particles`, ...) are
  integers in [1, 10^9], and `*_starts`, `*_warmup_*`, `*_begin`, `*_end`, `*_start` in [0, 10^9];
- network widths (`*_dims`) are positive integers.
"""

from __future__ import annotations

import math
import re
from dataclasses import fields
from typing import Any

from bench.errors import UserError

BIG = 10**9
COUNTS = {"candidates", "particles", "delay_update", "alpha_every", "repeat_samples", "micro_batch",
          "window_stride", "window_size", "update_epochs"}
RULES: list[tuple[str, float, float, bool]] = [  # (name pattern, low, high, low excluded)
    (r"(lr|.*_lr|lr_.*)", 0.0, 1.0, True),
    (r"gamma.*", 0.0, 1.0, True),
    (r"(gae_lambda|tau|.*_ratio|.*_fraction|quasi_p|flash_compress)", 0.0, 1.0, False),
    (r"(.*_coef|clip.*|.*_clip|.*std.*|sigma|.*weight_decay)", 0.0, math.inf, False),
    (r"(.*_starts|.*warmup.*|.*_begin|.*_end|.*_start)", 0, BIG, False),
    (r"(n_.*|.*_size|.*_steps|.*_epochs|.*_batch)", 1, BIG, False),
]


def convention(name: str) -> tuple[float, float, bool] | None:
    """The conventional (low, high, low excluded) of a field name, or None."""
    if name in COUNTS:
        return 1, BIG, False
    for pattern, low, high, open_low in RULES:
        if re.fullmatch(pattern, name):
            return low, high, open_low
    return None


def check_ranges(owner: str, cfg: Any, declared: dict[str, tuple[float, float]], prefix: str = "") -> None:
    """Raise a UserError naming the first value of `cfg` (a config dataclass) outside its range; `owner`
    is what --set addresses (a method's name, or "policy")."""
    defaults = type(cfg)()
    for f in fields(cfg):
        value, default = getattr(cfg, f.name), getattr(defaults, f.name)
        where = f"{owner}: {prefix}{f.name}={value!r}"
        fix = f"set it with --set {owner}.{prefix}{f.name}=<value>"
        if isinstance(value, bool) or value is None or isinstance(value, str):
            continue
        if isinstance(value, tuple):
            if f.name.endswith("_dims") and not all(isinstance(v, int) and 1 <= v <= BIG for v in value):
                raise UserError(f"{where}: every width must be a positive integer; {fix}")
            continue
        if isinstance(value, float) and not math.isfinite(value) and isinstance(default, float) \
                and math.isfinite(default):
            raise UserError(f"{where} is not a finite number; {fix}")
        rule = field_range(f.name, default, declared)
        if rule is None:
            continue
        low, high, open_low = rule
        if not _inside(value, low, high, open_low):
            bound = f"({low:g}" if open_low else f"[{low:g}"
            raise UserError(f"{where} is outside its range {bound}, {high:g}]; {fix}")


def field_range(name: str, default: Any, declared: dict[str, tuple[float, float]]) -> tuple[float, float, bool] | None:
    """The (low, high, low excluded) a field's value must lie in: declared, else its name's convention where its
    own default fits it (a convention that its default breaks does not fit that field), else None."""
    if name in declared:
        return *declared[name], False
    rule = convention(name)
    return rule if rule is not None and _inside(default, *rule) else None


def _inside(value: Any, low: float, high: float, open_low: bool) -> bool:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    return (low < value if open_low else low <= value) and value <= high

