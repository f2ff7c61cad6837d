"""Every committed report is what `bench report` makes of its committed results today: a report left
behind by a change of the results or of the report code fails here."""

from pathlib import Path

import pytest

from bench.report import generate

ROOT = Path(__file__).parents[1]
COMMITTED = sorted(p.name for p in (ROOT / "reports").iterdir() if (ROOT / "results" / p.name).is_dir())


def _without_stamp(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if not line.startswith("Generated ")]


def test_every_report_has_its_results():
    assert "leaderboard" in COMMITTED and len(COMMITTED) == len(list((ROOT / "reports").iterdir()))


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_report_matches_its_results(name, tmp_path):
    generate(ROOT / "results" / name, tmp_path)  # the defaults `bench report` uses
    committed = ROOT / "reports" / name
    assert _without_stamp(tmp_path / "leaderboard.md") == _without_stamp(committed / "leaderboard.md")
    assert (tmp_path / "aggregates.csv").read_text() == (committed / "aggregates.csv").read_text()
