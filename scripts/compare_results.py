"""Are two results directories the same results? Compares every row of the trials B holds (a subset of A's
is fine) in every column but the timings and provenance (`meta`); renamed config fields are matched through
each method's `hash_aliases`. Exit 0 and one line when equal, else the first difference and exit 1.

    .venv/bin/python scripts/compare_results.py results/reference-toy-quick /tmp/rerun
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from bench.registry import METHODS
from bench.results import load
from bench.spec import VOLATILE_COLUMNS


def normalized_config(method: str, config: str) -> dict:
    """A row's config with fields renamed after publication under their old names (hash_aliases)."""
    cfg = json.loads(config)
    for new, old in (METHODS.get(method).hash_aliases if method in METHODS.names() else {}).items():
        if new in cfg:
            cfg[old] = cfg.pop(new)
    return cfg


def comparable(df: pd.DataFrame) -> pd.DataFrame:
    df = df.sort_values(["trial_id", "eval_index"]).reset_index(drop=True)
    cfg = [json.dumps(normalized_config(m, c), sort_keys=True) for m, c in zip(df["method"], df["config"])]
    return df.drop(columns=[*VOLATILE_COLUMNS, "meta"]).assign(config=cfg)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args()
    a, b = load(args.a), load(args.b)
    a = a[a["trial_id"].isin(set(b["trial_id"]))]
    try:
        pd.testing.assert_frame_equal(comparable(a), comparable(b), check_exact=True)
    except AssertionError as exc:
        print(f"different: {str(exc).splitlines()[0]}")
        return 1
    print(f"equal: {b['trial_id'].nunique()} trials, {len(b)} rows, every column but timings and provenance")
    return 0


if __name__ == "__main__":
    sys.exit(main())
