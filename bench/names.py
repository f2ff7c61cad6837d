"""One rule for every file or directory name built from data (trial ids, suite, task and method names): figures,
diagnostics, videos, TensorBoard runs and exports all pass through `safe_name`, so no name read from a table can
climb out of its directory or hide itself."""

from __future__ import annotations

import re

MAX_LEN = 200


def safe_name(text: object, sep: str = "_") -> str:
    """`text` as one path component: every run of characters outside [A-Za-z0-9._=-] becomes `sep`, leading dots
    are dropped (no `..`, no hidden files), at most MAX_LEN characters, never empty."""
    name = re.sub(r"[^A-Za-z0-9._=-]+", sep, str(text)).lstrip(".")[:MAX_LEN]
    return name or sep
