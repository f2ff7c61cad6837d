"""`bench merge`: several results directories (their results, curves and exported policies) into one."""

from __future__ import annotations

import shutil
from pathlib import Path

from bench.curves import load_curves, merge_curves, write_curves
from bench.results import ResultsLock, load, load_many, write


def merge_dirs(sources: list[Path], dest: Path) -> int:
    """Add the trials of `sources` (results and curves) to `dest`, under dest's lock; a trial present in
    several with different rows is refused before anything is written (load_many). Exported policy files
    are copied beside. -> the number of trials dest did not have."""
    dest.mkdir(parents=True, exist_ok=True)
    with ResultsLock(dest):
        before = set(load(dest)["trial_id"])
        table = load_many([dest, *sources])
        curves = load_curves(dest)
        for src in sources:
            new = load_curves(src)
            new = new[~new["trial_id"].isin(set(curves["trial_id"]))]
            if len(new):
                curves = merge_curves(curves, new)
            for f in (src / "policies").glob("*.pt") if (src / "policies").is_dir() else ():
                target = dest / "policies" / f.name
                if not target.exists():
                    target.parent.mkdir(exist_ok=True)
                    shutil.copy2(f, target)
        table = table.sort_values(["trial_id", "eval_index"], kind="stable").reset_index(drop=True)
        write_curves(dest, curves)  # curves first, as a run writes them: results never point past them
        write(dest, table)
    return len(set(table["trial_id"]) - before)
