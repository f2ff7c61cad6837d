"""The README and docs/: numbers that are generated from the committed results, links that resolve, the
metrics glossary, and the house rules (a short README without dates or commit hashes, no in-house words)."""

import importlib.util
import json
import re
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).parents[1]
_spec = importlib.util.spec_from_file_location("leaderboard_tables", ROOT / "scripts/leaderboard_tables.py")
leaderboard_tables = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(leaderboard_tables)

DOCS = sorted(p for p in (ROOT / "docs").rglob("*.md") if "example-plugin" not in p.parts)
BASE_COLUMNS = {"suite", "task", "method", "seed", "budget", "trial_id", "config_hash"}


def _generated_block(text: str) -> str:
    m = re.search(r"<!-- generated: [^>]*-->\n(.*?)\n<!-- end generated -->", text, re.S)
    assert m, "no generated block"
    return m.group(1)


def test_reference_sweeps_doc_is_generated_from_the_committed_results():
    want = leaderboard_tables.references_doc(ROOT / "results")
    assert (ROOT / "docs/results/reference-sweeps.md").read_text() == want


def test_leaderboard_doc_tables_are_generated_from_the_committed_leaderboard():
    text = (ROOT / "docs/results/leaderboard.md").read_text()
    c = leaderboard_tables.cells(leaderboard_tables.load(ROOT / "results/leaderboard"))
    want = "\n\n".join(leaderboard_tables.table(c, g.split(",")) for g in ["metaworld,robosuite", "gym"])
    assert _generated_block(text) == want


def test_leaderboard_findings_table_is_the_reports_paired_verdicts():
    text = (ROOT / "docs/results/leaderboard.md").read_text()
    block = text.split("<!-- generated: trends -->\n")[1].split("\n<!-- end generated: trends -->")[0]
    report = ROOT / "reports/leaderboard"
    assert block == leaderboard_tables.trends_table(report) + "\n\n" + leaderboard_tables.power_table(report)


def test_leaderboard_doc_headline_is_the_reports_headline():
    doc = (ROOT / "docs/results/leaderboard.md").read_text().splitlines()
    report = (ROOT / "reports/leaderboard/leaderboard.md").read_text()
    start = doc.index(next(line for line in doc if line.startswith("| method | eval sampler | all suites")))
    rows = []
    for line in doc[start:]:
        if not line.startswith("|"):
            break
        rows.append(line)
    assert len(rows) >= 12 and "\n".join(rows) in report


def test_every_logged_metric_has_a_glossary_line():
    curves = pd.read_parquet(ROOT / "results/reference-toy-quick/curves.parquet")
    glossary = (ROOT / "docs/reference/metrics.md").read_text()
    logged = {c for c in curves.columns if c not in BASE_COLUMNS and curves[c].notna().any()}
    assert logged and not [c for c in sorted(logged) if f"| `{c}` |" not in glossary]


def test_readme_is_a_short_guide_without_dates_or_commit_hashes():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text)
    assert not re.search(r"\b(commit|at) [0-9a-f]{7}\b", text)


def test_no_in_house_words_in_the_product():
    words = re.compile(r"main job|the card|card's|\blent\b", re.I)
    paths = [ROOT / "README.md", *DOCS, *(ROOT / "bench").rglob("*.py"), *(ROOT / "methods").glob("*.py"),
             *(ROOT / "suites").glob("*.py"), *(ROOT / "scripts").glob("*")]
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in paths if p.is_file()
            for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1) if words.search(line)]
    assert not hits


def test_paths_named_in_the_readme_and_docs_exist():
    pat = re.compile(r"`((?:docs|bench|methods|suites|scripts|tests|results|reports)/[A-Za-z0-9_./-]+)`")
    missing = []
    for p in [ROOT / "README.md", *DOCS]:
        for path in pat.findall(p.read_text()):
            path = path.rstrip(".")
            if "*" in path or "<" in path or path.startswith(("results/results", "reports/leaderboard.")):
                continue  # a sweep's own outputs, not committed
            if not (ROOT / path).exists():
                missing.append(f"{p.relative_to(ROOT)}: {path}")
    assert not missing


def _blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, re.S)


def test_every_bench_command_in_the_readme_and_docs_parses():
    import shlex

    from bench.cli import _parser

    seen = 0
    for p in [ROOT / "README.md", *DOCS]:
        for block in _blocks(p.read_text(), "bash"):
            for line in block.splitlines():
                words = shlex.split(line.split(" #")[0])
                if words and words[0] in ("bench", ".venv/bin/bench"):
                    _parser().parse_args(words[1:])  # a flag that does not exist exits here
                    seen += 1
    assert seen >= 15


def test_python_snippets_are_excerpts_of_the_tested_example_or_use_the_public_api():
    """The method snippets in the README and the plug-in guide are lines of the example plug-in that
    tests/test_plugins.py installs and runs (a `...` body stands for the file's); others compile and
    import only public names."""
    import bench

    def code(line: str) -> str:
        return re.sub(r"\s+#.*$", "", line).strip().removesuffix(" ...").strip()

    example = {code(line) for line in (ROOT / "docs/example-plugin/vpg_plugin/vpg.py").read_text().splitlines()}
    for p in [ROOT / "README.md", ROOT / "docs/guide/plugins.md"]:
        for block in _blocks(p.read_text(), "python"):
            for line in block.splitlines():
                if code(line) and not code(line).startswith("#"):
                    assert code(line) in example, f"{p.name}: {code(line)!r} is not a line of the example plug-in"
    for block in _blocks((ROOT / "docs/guide/evaluation.md").read_text(), "python"):
        tree = compile(block, "snippet", "exec", flags=0x400)  # ast.PyCF_ONLY_AST
        for node in tree.body:
            if getattr(node, "module", None) == "bench":
                assert all(a.name in bench.__all__ for a in node.names)


def test_toml_snippets_are_entries_of_the_example_packages_or_valid_run_configs(tmp_path):
    """A TOML block is either a plug-in's entry points (found in an example package) or a `bench run
    --config` file that the reader accepts."""
    import tomllib

    from bench.runconfig import read_run_config

    packages = [tomllib.loads((ROOT / f"docs/{d}/pyproject.toml").read_text())
                for d in ("example-plugin", "example-suite-plugin")]
    blocks = [b for p in [ROOT / "README.md", *DOCS] for b in _blocks(p.read_text(), "toml")]
    assert blocks
    for block in blocks:
        snippet = tomllib.loads(block)
        if "project" not in snippet:
            (tmp_path / "run.toml").write_text(block)
            assert read_run_config(str(tmp_path / "run.toml"))
            continue
        for group, entries in snippet["project"]["entry-points"].items():
            assert any(pkg["project"]["entry-points"].get(group, {}).items() >= entries.items() for pkg in packages)


@pytest.mark.parametrize("script, name", [("pretrained_scores", "bc-curves"), ("demo_quality", "demo-quality")])
def test_results_table_is_generated_from_its_rows(script, name):
    """docs/results/{bc-curves,demo-quality}.md are what their scripts make of the json beside them."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location(script, ROOT / f"scripts/{script}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = json.loads((ROOT / f"docs/results/{name}.json").read_text())
    assert (ROOT / f"docs/results/{name}.md").read_text() == mod.table(rows)


def test_readme_starts_are_the_curves_at_the_recipe():
    """The README's table of starts is what scripts/pretrained_scores.py computes from bc-curves.json for
    today's demonstrations (their content keys) and the recipe's BC steps."""
    import json

    spec = importlib.util.spec_from_file_location("pretrained_scores", ROOT / "scripts/pretrained_scores.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = json.loads((ROOT / "docs/results/bc-curves.json").read_text())
    table = mod.starts_table(rows)
    assert table in (ROOT / "README.md").read_text()
    assert table.count(" seed") >= 4  # measured starts, not only "not measured"


def test_sac_vs_sb3_note_is_generated_from_its_runs_and_its_reading_quotes_them(tmp_path):
    """docs/notes/sac-scratch-vs-sb3.md is `scripts/vs_sb3.py --algo sac --report-only` of its json, and the
    hand-written reading quotes the numbers that json gives."""
    import json
    import shutil

    spec = importlib.util.spec_from_file_location("vs_sb3", ROOT / "scripts/vs_sb3.py")
    vs = importlib.util.module_from_spec(spec)
    import sys

    sys.modules["vs_sb3"] = vs  # its dataclasses look their module up
    spec.loader.exec_module(vs)
    notes = ROOT / "docs/notes"
    for name in ("sac-scratch-vs-sb3.json", "sac-scratch-vs-sb3.reading.md"):
        shutil.copy(notes / name, tmp_path / name)
    data = json.loads((notes / "sac-scratch-vs-sb3.json").read_text())
    vs.write_md(data, tmp_path)
    assert (tmp_path / "sac-scratch-vs-sb3.md").read_text() == (notes / "sac-scratch-vs-sb3.md").read_text()
    reading = (notes / "sac-scratch-vs-sb3.reading.md").read_text()
    methods = (ROOT / "docs/reference/methods.md").read_text()
    import numpy as np

    for impl in ("ours", "sb3"):
        last5 = [np.mean([r["return_mean"] for r in run["rows"][-5:]]) for run in data["runs"] if run["impl"] == impl]
        quoted = f"{np.mean(last5):.0f} ± {np.std(last5):.0f}"
        assert quoted in reading and quoted in methods
    final = {run["impl"]: [] for run in data["runs"]}
    for run in data["runs"]:
        final[run["impl"]].append(run["rows"][-1]["return_mean"])
    assert f"{np.mean(final['ours']):.0f} vs {np.mean(final['sb3']):.0f}" in reading


def test_every_test_the_reliability_page_names_exists():
    text = (ROOT / "docs/reference/reliability.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ") and "::" in line]
    named = []
    for row in rows:
        current = None
        for file, name in re.findall(r"`(test_\w+\.py)?::(\w+)`", row):
            current = file or current
            named.append((current, name))
    assert len(named) >= 20
    missing = [f"{f}::{n}" for f, n in named if f"def {n}(" not in (ROOT / "tests" / f).read_text()]
    assert not missing, missing


def test_every_harness_module_is_on_the_architecture_page():
    """The module map of docs/architecture.md names every file of bench/ (a new module is added there too)."""
    text = (ROOT / "docs/architecture.md").read_text()
    modules = sorted(p.name for p in (ROOT / "bench").glob("*.py") if p.name != "__init__.py")
    missing = [m for m in modules if not re.search(rf"^  {re.escape(m)}\s", text, re.M)]
    assert len(modules) > 40 and not missing, missing


def test_the_performance_page_quotes_its_latest_bench_perf_run():
    """docs/notes/performance.md's generated block equals scripts/perf_tables.py's output from the JSON of the
    `bench perf` run it names (so the page quotes only numbers that run measured)."""
    spec = importlib.util.spec_from_file_location("perf_tables", ROOT / "scripts/perf_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = (ROOT / "docs/notes/performance.md").read_text()
    source = re.search(r"From `(docs/notes/perf-[\d-]+\.json)`", text).group(1)
    assert mod.block(ROOT / source) in text


def test_the_rsm_critic_notes_are_generated_from_their_runs():
    """docs/notes/rsm-critics.md is scripts/rsm_critics.py's table of the runs in docs/notes/rsm-critics.json,
    and the methods page quotes the toy preset's last measurement and the utd 0.2 run's first and last ones
    as that file holds them."""
    spec = importlib.util.spec_from_file_location("rsm_critics", ROOT / "scripts/rsm_critics.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    runs = json.loads((ROOT / "docs/notes/rsm-critics.json").read_text())
    assert (ROOT / "docs/notes/rsm-critics.md").read_text() == mod.table(runs)
    last = next(r for r in runs if not r["settings"])["rows"][-1]
    quoted = (f"at {last['env_steps']:,} env steps ({last['updates']} updates): within a row the learned Q's "
              f"correlation with the true Q is {last['cand_row_corr']:+.2f}")
    methods = " ".join((ROOT / "docs/reference/methods.md").read_text().split())
    assert quoted in methods
    ref = next(r for r in runs if r["settings"] == {"rsm.utd": "0.2"})["rows"]
    first, end = ref[0], ref[-1]
    quoted = (f"from {first['cand_row_corr']:+.2f} at {first['updates']:,} updates to {end['cand_row_corr']:+.2f} "
              f"at {end['updates']:,}, and the learned weights' target from {first['target_learned_w']:.3f} to "
              f"{end['target_learned_w']:.3f}")
    assert quoted in methods


def test_the_two_thread_figures_are_those_of_their_bench_perf_runs():
    """docs/notes/performance.md's threads 1 vs 2 figures equal the two `bench perf --json` files it names."""
    text = " ".join((ROOT / "docs/notes/performance.md").read_text().split())
    rows = {t: {r["method"]: r for r in json.loads((ROOT / f"docs/notes/perf-threads{t}-2026-12-21.json").read_text())
                ["methods"]} for t in (1, 2)}
    for m in ("dppo", "dsrl"):
        a, b = rows[1][m]["env_steps_per_s"], rows[2][m]["env_steps_per_s"]
        assert rows[1][m]["threads"] == 1 and rows[2][m]["threads"] == 2
        assert f"{m} {a:,.0f} -> {b:,.0f} env steps/s (x{b / a:.2f})" in text

def test_the_quoted_80k_curves_are_the_json_s():
    """docs/reference/pretraining.md quotes the `to 80k` diffusion curves point by point: they are bc-curves.json's."""
    rows = json.loads((ROOT / "docs/results/bc-curves.json").read_text())
    text = (ROOT / "docs/reference/pretraining.md").read_text()
    quoted = re.findall(r"^- (pick-place|push), seed (\d): ([\d / ]+)$", text, re.M)
    assert len(quoted) == 4
    for task, seed, points in quoted:
        got = sorted((r["bc_steps"], r["normalized_score"]) for r in rows if r.get("label") == "to 80k"
                     and r["task"] == f"{task}-v3" and r["seed"] == int(seed) and r["family"] == "diffusion")
        assert [f"{v:.0f}" for _, v in got] == points.split(" / "), (task, seed)
        assert [s for s, _ in got] == list(range(10_000, 80_001, 10_000))


def test_the_quoted_evaluation_timings_are_the_json_s():
    """docs/notes/performance.md quotes the before / after seconds of docs/notes/eval-skip-2026-12-21.json."""
    runs = json.loads((ROOT / "docs/notes/eval-skip-2026-12-21.json").read_text())["runs"]
    text = (ROOT / "docs/notes/performance.md").read_text()
    for r in runs:
        line = (f"{r['success_rate']:.0%} success): {r['before_s']:.1f} s -> {r['after_s']:.1f} s "
                f"(x{r['before_s'] / r['after_s']:.2f})")
        assert r["identical_output"] and line in text, line
