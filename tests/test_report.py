"""`bench report` on a small synthetic results directory: every output, determinism, failed/missing/dropped runs
listed, and the HTML rendered by headless Chromium where it is installed."""

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from bench import results as res
from bench.analysis import analyze, final_rows
from bench.cli import main
from bench.report import generate
from bench.report_timing import synthetic_results

FIGURES = ["headline", "aggregates", "profiles", "improvement", "efficiency_env_steps", "efficiency_wall_s",
           "efficiency_nfe", "task_curves"]
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
REPS = 200


def _toy_table() -> pd.DataFrame:
    """2 tasks x 3 methods x 3 seeds, with:
    - task01/method02/seed 2 not run (the table is cut at 17 trials),
    - task00/method01/seed 1 failed,
    - method_partial run on task00 only (left out of the aggregates)."""
    df = synthetic_results(17, n_tasks=2, n_methods=3, fail_rate=0.0)
    fail = (df["task"] == "task00") & (df["method"] == "method01") & (df["seed"] == 1)
    row = df[fail].iloc[[0]].copy()
    row[["status", "eval_index", "error"]] = ["failed", -1, "Traceback (most recent call last):\nValueError: boom"]
    for c in ["env_steps", "normalized_score", "return_mean", "success_rate", "nfe"]:
        row[c] = float("nan")
    part = df[(df["task"] == "task00") & (df["method"] == "method00")].copy()
    part["method"] = "method_partial"
    part["normalized_score"] = part["normalized_score"] + 5
    part["trial_id"] = [res.trial_id(r) for r in part[res.KEY].to_dict("records")]
    out = pd.concat([df[~fail], row, part], ignore_index=True)
    return out.sort_values(["trial_id", "eval_index"], kind="stable").reset_index(drop=True)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    results_dir = root / "results"
    results_dir.mkdir()
    res.write(results_dir, _toy_table())
    first = generate(results_dir, root / "a", reps=REPS, seed=0)
    generate(results_dir, root / "b", reps=REPS, seed=0)
    return {"root": root, "results": results_dir, "a": root / "a", "b": root / "b", "paths": first}


def test_writes_every_output(toy):
    out = toy["a"]
    for name in ["leaderboard.md", "leaderboard.html", "aggregates.csv", "aggregates.json"]:
        assert (out / name).stat().st_size > 0, name
    for fig in FIGURES:
        for ext in ("png", "svg"):
            path = out / "figures" / f"synth_synthetic_{fig}.{ext}"
            assert path.stat().st_size > 1000, path
    assert (out / "figures" / "synth_synthetic_aggregates.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(toy["paths"]) == {"markdown", "html", "csv", "json", "figures", "diagnostics"}


def test_byte_identical_apart_from_the_timestamp_line(toy):
    files = sorted(p.relative_to(toy["a"]) for p in toy["a"].rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(toy["b"]) for p in toy["b"].rglob("*") if p.is_file())
    for rel in files:
        a, b = (toy["a"] / rel).read_bytes(), (toy["b"] / rel).read_bytes()
        if rel.name in ("leaderboard.md", "leaderboard.html"):
            la, lb = a.decode().splitlines(), b.decode().splitlines()
            assert len(la) == len(lb)
            diff = [i for i, (x, y) in enumerate(zip(la, lb)) if x != y]
            stamp = [i for i, x in enumerate(la) if "Generated " in x]
            assert len(stamp) == 1 and set(diff) <= set(stamp), rel
        else:
            assert a == b, rel


def test_markdown_lists_failed_missing_dropped_and_provenance(toy):
    md = (toy["a"] / "leaderboard.md").read_text()
    for heading in ["## synth / synthetic", "### Aggregates", "### Probability of improvement", "### Per task",
                    "### Missing runs", "## Failed trials", "## Provenance"]:
        assert heading in md, heading
    failed = md.split("## Failed trials")[1].split("## Provenance")[0]
    assert "| synth | synthetic | task00 | method01 | 1 | failed | ValueError: boom |" in failed
    missing = md.split("### Missing runs")[1].split("### Figures")[0]
    assert "| task00 | method01 | 2 | 3 | 1 | 1: failed |" in missing
    assert "| task01 | method02 | 2 | 3 | 2 | 2: not run |" in missing
    assert "| task01 | method_partial | 0 | 3 | 0 1 2 |" in missing
    assert "| method_partial | no finished run on task(s) task01 |" in md
    assert "| task01 | method01 | 1 | this seed did not finish on every task of the group |" in md
    assert "| task00 | method02 | 2 | this seed did not finish on every task of the group |" in md
    assert "Fewer than 5 runs per task" in md
    assert f"{REPS} replicates, seed 0" in md
    for key in ["git revisions: synthetic", "versions: diffrl-bench synthetic", "hardware: synthetic", "budgets:",
                "trials: 20 (failed: 1, ok: 19)", "trials finished:"]:
        assert key in md, key
    agg = md.split("### Aggregates")[1].split("Left out of the aggregates")[0]
    assert "method_partial" not in agg and all(f"method0{i}" in agg for i in range(3))


def test_numbers_files(toy):
    csv = pd.read_csv(toy["a"] / "aggregates.csv")
    doc = json.loads((toy["a"] / "aggregates.json").read_text())
    assert len(doc["rows"]) == len(csv)
    assert doc["settings"]["reps"] == REPS and doc["settings"]["seed"] == 0
    agg = csv[csv["section"] == "aggregate"]
    assert sorted(set(agg["metric"])) == ["iqm", "mean", "median", "optimality_gap"]
    assert sorted(set(agg["method"])) == ["method00", "method01", "method02"]
    assert (agg["ci_low"] <= agg["estimate"] + 1e-9).all() and (agg["estimate"] <= agg["ci_high"] + 1e-9).all()
    # method01 keeps the seeds finished on both tasks (0 and 2), method02 seeds 0 and 1
    assert doc["groups"][0]["seeds_used"] == {"method00": [0, 1, 2], "method01": [0, 2], "method02": [0, 1]}
    poi = csv[csv["section"] == "probability_of_improvement"]
    assert len(poi) == 6
    for section in ["performance_profile", "sample_efficiency_env_steps", "sample_efficiency_wall_s",
                    "sample_efficiency_nfe", "per_task", "learning_curve_env_steps"]:
        assert (csv["section"] == section).any(), section
    # per-task rows use every finished seed of the cell, method_partial included
    pt = csv[(csv["section"] == "per_task") & (csv["task"] == "task00")]
    assert dict(zip(pt["method"], pt["n_runs"])) == {"method00": 3, "method01": 2, "method02": 3, "method_partial": 3}


def test_cli_report_with_reps(toy, capsys):
    out = toy["root"] / "cli"
    assert main(["report", "--results", str(toy["results"]), "--out", str(out), "--reps", "50", "--seed", "3"]) == 0
    assert "leaderboard.md" in capsys.readouterr().out
    assert "50 replicates, seed 3" in (out / "leaderboard.md").read_text()
    assert json.loads((out / "aggregates.json").read_text())["settings"]["reps"] == 50
    assert main(["report", "--results", str(toy["results"]), "--out", str(out), "--reps", "0"]) == 2
    assert "--reps must be a positive integer" in capsys.readouterr().err
    for bad in ("0", "-1", "nan", "inf", "five"):
        assert main(["report", "--results", str(toy["results"]), "--out", str(out), "--margin", bad]) == 2
        assert "--margin must be a number of normalized points" in capsys.readouterr().err


def test_the_margin_decides_similar_verdicts(toy):
    """A wider equivalence margin turns unresolved pairs into 'similar' ones (and never into differences)."""
    df = res.load(toy["results"])
    narrow, wide = (analyze(df, 50, 0, margin=m).groups[0] for m in (0.5, 60.0))
    v = {(p.method, p.versus): p.verdict for p in narrow.pairs}
    w = {(p.method, p.versus): p.verdict for p in wide.pairs}
    assert v.keys() == w.keys() and v
    assert all(w[k] == v[k] for k in v if ">" in v[k])
    assert any(w[k].startswith("similar (within ±60)") and not v[k].startswith("similar") for k in v)


def test_empty_results_is_a_user_error(tmp_path, capsys):
    (tmp_path / "r").mkdir()
    assert main(["report", "--results", str(tmp_path / "r"), "--out", str(tmp_path / "o")]) == 2
    assert "no results" in capsys.readouterr().err


def test_html_is_self_contained(toy):
    page = (toy["a"] / "leaderboard.html").read_text()
    assert "http://" not in page and "https://" not in page and "<link" not in page
    assert page.count('src="data:image/png;base64,') == len(FIGURES)
    for tid in ["agg0", "poi0", "task0", "miss0", "failed"]:
        assert f'<table id="{tid}" class="sortable">' in page


def _chromium(*args: str, timeout: int = 180) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                           "--disable-component-update", "--disable-sync", "--no-first-run", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium) to render the HTML")
def test_chromium_renders_tables_and_figures(toy, tmp_path):
    page = toy["a"] / "leaderboard.html"
    shot = tmp_path / "shot.png"
    r = _chromium(f"--user-data-dir={tmp_path / 'profile1'}", f"--screenshot={shot}", "--window-size=1400,2000",
                  page.resolve().as_uri())
    assert shot.exists() and shot.stat().st_size > 10_000, r.stderr[-2000:]
    # the DOM after scripts ran, with two clicks on the per-task table's score header replayed by a script
    sorted_copy = tmp_path / "sorted.html"
    sorted_copy.write_text(page.read_text().replace(
        "</body>", "<script>sortTable('task0',4);sortTable('task0',4);</script></body>"))
    r = _chromium(f"--user-data-dir={tmp_path / 'profile2'}", "--dump-dom", sorted_copy.resolve().as_uri())
    dom = r.stdout
    assert '<table id="agg0" class="sortable"' in dom, r.stderr[-2000:]
    assert '<table id="poi0" class="sortable"' in dom and '<table id="failed" class="sortable"' in dom
    assert dom.count('<img alt="synth_synthetic_') == len(FIGURES)
    assert dom.count('src="data:image/png;base64,') == len(FIGURES)
    body = dom.split('<table id="task0"')[1].split("<tbody>")[1].split("</tbody>")[0]
    scores = [float(re.findall(r'<td data-v="([^"]+)"', row)[0]) for row in body.split("<tr>")[1:]]
    assert len(scores) == 7 and scores == sorted(scores, reverse=True)  # by the numbers; second click: descending
    original = (toy["a"] / "leaderboard.html").read_text().split('<table id="task0"')[1].split("</tbody>")[0]
    assert [float(v) for v in re.findall(r'<tr>(?:<td>[^<]*</td>){4}<td data-v="([^"]+)"',
                                         original)] != scores  # the script did reorder the rows


FOLD_JS = """<script>window.addEventListener('load',()=>{const top=e=>e?Math.round(e.getBoundingClientRect().top
+window.scrollY):-1;const q=s=>document.querySelector(s);const p=[...document.querySelectorAll('p')];
document.body.setAttribute('data-fold',JSON.stringify({h:window.innerHeight,
figure:top(q('img[alt$="_headline"]')),power:top(p.find(e=>e.innerText.startsWith('Power:'))),
verdicts:top(p.find(e=>e.innerText.startsWith('Paired verdicts'))),diagnostics:top(q('a[href="diagnostics.html"]')),
dense:top(q('table'))}));});</script></body>"""


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium) to render the HTML")
def test_chromium_first_screen_answers_which_method_and_how_sure(toy, tmp_path):
    """Rendered at 1400 x 1000, the start -> final figure, the paired verdicts and the power line lie on the first
    screen, and every dense table below them. (These results have no training curves, so no diagnostics page to
    link: tests/test_curves.py checks the link.)"""
    copy = tmp_path / "fold.html"
    copy.write_text((toy["a"] / "leaderboard.html").read_text().replace("</body>", FOLD_JS))
    r = _chromium(f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1400,1000", "--dump-dom",
                  copy.resolve().as_uri())
    fold = json.loads(html.unescape(re.search(r'data-fold="([^"]+)"', r.stdout).group(1)))
    assert 0 <= fold["figure"] < fold["verdicts"] < fold["power"] < fold["h"] and fold["diagnostics"] == -1, fold
    assert fold["dense"] > fold["power"], fold


def test_per_task_pretrained_score_and_improvement(toy):
    """The per-task table puts the pretrained score (env step 0) and each cell's mean improvement over it
    beside the final score, each with its CI, computed from the rows independently here."""
    csv = pd.read_csv(toy["a"] / "aggregates.csv")
    df = _toy_table()
    ok = df[df["status"] == "ok"].sort_values(["trial_id", "eval_index"])
    first = ok.groupby("trial_id").head(1).set_index("trial_id")["normalized_score"]
    last = ok.groupby("trial_id").tail(1).set_index("trial_id")
    for (task, method), g in last.groupby(["task", "method"]):
        start = first[g.index].to_numpy()
        gain = g["normalized_score"].to_numpy() - start
        rows = csv[(csv["task"] == task) & (csv["method"] == method)].set_index("section")
        assert rows.loc["per_task_pretrained", "estimate"] == pytest.approx(start.mean())
        assert rows.loc["per_task_improvement", "estimate"] == pytest.approx(gain.mean())
        assert rows.loc["per_task_improvement", "ci_low"] <= gain.mean() + 1e-9 <= rows.loc[
            "per_task_improvement", "ci_high"] + 2e-9
    md = (toy["a"] / "leaderboard.md").read_text()
    assert "pretrained (step 0) [95% CI]" in md and "improvement [95% CI]" in md and "optimizer steps" in md


def test_aggregate_pretrained_and_improvement_iqm(toy):
    """The aggregate table's pretrained and improvement IQMs are the IQMs of the same runs' step-0 scores and of
    final - step 0, over the seeds each method finished on every task (method01: seeds 0 and 2), computed here
    from the rows with scipy's trimmed mean."""
    from scipy.stats import trim_mean

    csv = pd.read_csv(toy["a"] / "aggregates.csv")
    doc = json.loads((toy["a"] / "aggregates.json").read_text())
    ok = _toy_table().query("status == 'ok'").sort_values(["trial_id", "eval_index"])
    first = ok.groupby("trial_id").head(1).set_index(["method", "seed", "task"])["normalized_score"]
    last = ok.groupby("trial_id").tail(1).set_index(["method", "seed", "task"])["normalized_score"]
    for method, seeds in doc["groups"][0]["seeds_used"].items():
        keys = [(method, s, t) for s in seeds for t in ("task00", "task01")]
        start, gain = first.loc[keys].to_numpy(), last.loc[keys].to_numpy() - first.loc[keys].to_numpy()
        rows = csv[(csv["method"] == method) & (csv["metric"] == "iqm")].set_index("section")
        assert rows.loc["aggregate_pretrained", "estimate"] == pytest.approx(trim_mean(start, 0.25))
        assert rows.loc["aggregate_improvement", "estimate"] == pytest.approx(trim_mean(gain, 0.25))
        lo, hi = rows.loc["aggregate_improvement", ["ci_low", "ci_high"]]
        assert lo <= trim_mean(gain, 0.25) + 1e-9 <= hi + 2e-9 and lo < hi
    agg = (toy["a"] / "leaderboard.md").read_text().split("### Aggregates")[1].split("\n\n")[1]
    assert "| pretrained IQM | IQM | improvement IQM |" in agg


def test_headline_table_has_every_group_and_method(toy):
    """The headline opens the report: a column per (suite, budget) group, a row per method with the sampler
    its trials were evaluated with, each cell the group's final IQM with its CI; a method missing a task of
    the group says so instead of a number."""
    doc = json.loads((toy["a"] / "aggregates.json").read_text())
    csv = pd.read_csv(toy["a"] / "aggregates.csv")
    md = (toy["a"] / "leaderboard.md").read_text()
    head = md.split("## Headline: final IQM per suite")[1].split("\n## ")[0]
    lines = [ln for ln in head.splitlines() if ln.startswith("| ")]
    labels = " | ".join(f"{g['suite']} / {g['budget']}" for g in doc["groups"])
    assert lines[0] == f"| method | eval sampler | {labels} |"
    cells = {ln.split(" | ")[0][2:]: ln for ln in lines[1:]}
    assert set(cells) == {"method00", "method01", "method02", "method_partial"}
    assert "not in the aggregates" in cells["method_partial"]
    assert cells["method01"].startswith("| method01 | ode | ") and cells["method00"].startswith("| method00 | ddpm | ")
    for m in ("method00", "method01", "method02"):
        row = csv[(csv["section"] == "aggregate") & (csv["metric"] == "iqm") & (csv["method"] == m)].iloc[0]
        assert f"{row['estimate']:.1f} [{row['ci_low']:.1f}, {row['ci_high']:.1f}]" in cells[m]


def test_headline_lists_each_sampler_once():
    """A method scored with different samplers across groups (or within one, joined "a, b") shows each once."""
    from types import SimpleNamespace

    from bench.report import headline_table

    def group(label, sampler):
        g = SimpleNamespace(methods=["m"], label=label, seeds={"m": [0, 1]})
        return SimpleNamespace(group=g, compute={"m": {"eval_sampler": sampler}},
                               aggregates={"m": {"iqm": (1.0, 0.5, 2.0)}}, ranks={"m": "1"})

    head, rows = headline_table(SimpleNamespace(groups=[group("all / quick", "ddpm, ode"), group("a / quick", "ode"),
                                                        group("b / quick", "ddpm")]))
    assert head == ["method", "eval sampler", "all / quick", "a / quick", "b / quick"]
    assert rows[0][:2] == ["m", "ddpm, ode"]


def test_compute_beside_a_rank_counts_only_the_ranked_runs():
    df = _toy_table()
    result = analyze(df, reps=REPS, seed=0)
    g = next(r for r in result.groups if r.group.suite == "synth")
    final, _ = final_rows(df)
    final = final[(final["suite"] == "synth") & final["normalized_score"].notna()]
    for m in ("method01", "method02"):  # each has a seed that did not finish on every task (dropped)
        rows = final[final["method"] == m]
        ranked = rows[rows["seed"].astype(int).isin(g.group.seeds[m])]
        assert len(ranked) < len(rows)
        for k in ("wall_s", "grad_steps", "nfe"):
            want = ranked.groupby("task")[k].mean().mean()
            assert g.compute[m][k] == pytest.approx(want, rel=1e-12), (m, k)
        everything = rows.groupby("task")["wall_s"].mean().mean()
        assert g.compute[m]["wall_s"] != pytest.approx(everything, rel=1e-9)


def test_scores_rank_under_the_common_sampler_and_show_the_own_beside_it(tmp_path):
    """A method evaluated with its own sampler (an ODE) is ranked by its family's common one (DDPM) by
    default; `own` ranks by its own; tables written before the common columns keep their own scores."""
    df = _toy_table()
    ode = df["method"] == "method01"
    df["common_sampler"], df["common_score"] = "ddpm", df["normalized_score"]
    df["common_success_rate"], df["common_return_mean"] = df["success_rate"], df["return_mean"]
    df.loc[ode, "eval_sampler"] = "ode"
    df.loc[ode, "normalized_score"] = df.loc[ode, "normalized_score"] + 40  # scored higher by its own sampler
    common, own = analyze(df, reps=REPS, seed=0), analyze(df, reps=REPS, seed=0, basis="own")
    old = analyze(df.drop(columns=[c for c in df if c.startswith("common_")]), reps=REPS, seed=0)
    iqm = lambda a: next(r for r in a.groups if r.group.suite == "synth").aggregates["method01"]["iqm"][0]  # noqa: E731
    assert iqm(own) == pytest.approx(iqm(common) + 40) and iqm(old) == iqm(own)
    rows = next(r for r in common.groups if r.group.suite == "synth").per_task
    m1 = rows[rows["method"] == "method01"].iloc[0]
    assert m1["eval_sampler"] != "ode" and m1["own_sampler"] == "ode"
    assert m1["own_score"] == pytest.approx(m1["score"] + 40)
    results = tmp_path / "results"
    results.mkdir()
    res.write(results, df)
    md = generate(results, tmp_path / "report", reps=REPS, seed=0)["markdown"].read_text()
    assert "common evaluation sampler" in md and f"ode: {m1['own_score']:.1f}" in md
