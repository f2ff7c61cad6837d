"""`bench merge`: several results directories (their results, curves and exported policies) into one."""

from __future__ import annotations

import shutil
from pathlib import Path

from bench.curves import load_curves, merge_curves, write_curves
from bench.export import read_blob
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
        exports = []
        for src in sources:
            new = load_curves(src)
            new = new[~new["trial_id"].isin(set(curves["trial_id"]))]
            if len(new):
                curves = merge_curves(curves, new)
            for f in sorted((src / "policies").glob("*")) if (src / "policies").is_dir() else ():
                if (f.suffix == ".pt" or f.is_dir()) and not (dest / "policies" / f.name).exists():
                    read_blob(f)  # every export verified (its checksum) before anything is written
                    exports.append(f)
        for f in exports:
            target = dest / "policies" / f.name
            target.parent.mkdir(exist_ok=True)
            if f.is_dir():
                shutil.copytree(f, target)
            else:
                shutil.copy2(f, target)
        table = table.sort_values(["trial_id", "eval_index"], kind="stable").reset_index(drop=True)
        write_curves(dest, curves)  # curves first, as a run writes them: results never point past them
        write(dest, table)
    return len(set(table["trial_id"]) - before)
