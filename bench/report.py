"""`bench report`: leaderboard.md, one self-contained leaderboard.html, figures/ (PNG + SVG), aggregates.csv/.json.

Statistics (bench/stats.py, rules in bench/analysis.py): final-evaluation normalized scores, per (suite, budget)
a (runs x tasks) matrix per method; IQM, mean, median and optimality gap with 95% stratified-bootstrap
percentile CIs; performance profiles; probability of improvement; IQM curves against env steps, wall-clock
and NFE. Ranks only where IQM intervals separate. The same results, reps and seed give byte-identical files,
apart from the one "Generated <timestamp>" line of leaderboard.md and leaderboard.html.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import math
import os
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from bench import analysis, report_screen, stats
from bench import results as res
from bench.analysis import Analysis, GroupResult
from bench.comparisons import power_sentence
from bench.errors import UserError
from bench.names import safe_name
from bench.paired import ALPHA, MARGIN, POWER

Cell = str | tuple[str, float]  # text, or (text, sort key)
Table = tuple[list[str], list[list[Cell]]]


def _ci(t: tuple[float, float, float], nd: int = 1, runs: int = 2) -> Cell:
    """An estimate with its interval; with one run, the estimate alone (a bootstrap of one run is a point)."""
    p, lo, hi = t
    return (f"{p:.{nd}f} [{lo:.{nd}f}, {hi:.{nd}f}]" if runs > 1 else f"{p:.{nd}f} (1 run)", p)


def _num(v: float, nd: int = 2) -> Cell:
    return (f"{v:.{nd}f}", v) if isinstance(v, float) and math.isfinite(v) else str(v)


def _slug(text: str) -> str:
    return safe_name(text, "-")


def aggregate_table(r: GroupResult) -> Table:
    g, agg, ranks = r.group, r.aggregates, r.ranks
    names = sorted(agg, key=lambda m: (-agg[m]["iqm"][0], m))
    comp = r.compute
    order = {m: int(ranks[m].lstrip("=")) if ranks[m] != analysis.UNRANKED else 10**6 for m in ranks}
    n = {m: len(g.seeds[m]) for m in names}
    rows = [[(ranks[m], order[m]), m + (" (no optimizer step)" if not comp[m]["grad_steps"] > 0 else "")
             + (" (did not learn here)" if m in r.collapsed else ""), comp[m]["eval_sampler"], str(len(g.tasks)),
             str(n[m]), _ci(r.pretrained[m]["iqm"], runs=n[m]), _ci(agg[m]["iqm"], runs=n[m]),
             _ci(r.improvement[m]["iqm"], runs=n[m]), _ci(agg[m]["mean"], runs=n[m]),
             _ci(agg[m]["median"], runs=n[m]), _ci(agg[m]["optimality_gap"], runs=n[m]),
             _num(comp[m]["env_steps"], 0), _num(comp[m]["grad_steps"], 0), _num(comp[m]["nfe"], 0),
             _num(comp[m]["wall_s"], 0)]
            for m in names]
    return ["rank (paired)", "method", "eval sampler", "tasks", "runs/task", "pretrained IQM", "IQM",
            "improvement IQM", "mean", "median", "optimality gap", "env steps/run", "optimizer steps/run", "NFE/run",
            "wall s/run"], rows


def headline_table(result: Analysis) -> Table:
    """One row per method, one column per (suite, budget) group: final IQM [95% CI], its rank and runs per task
    ('not in the aggregates' where the method lacks a run on some task of the group)."""
    groups = result.groups
    methods = sorted({m for r in groups for m in r.group.methods})
    rows = []
    for m in methods:
        used = (r.compute[m]["eval_sampler"] for r in groups if m in r.compute)
        row: list[Cell] = [m, analysis.merge_samplers(used)]
        for r in groups:
            if m in r.aggregates:
                n = len(r.group.seeds[m])
                row.append((f"{_text(_ci(r.aggregates[m]['iqm'], runs=n))} rank {r.ranks[m]}, {n} run(s)/task",
                            r.aggregates[m]["iqm"][0]))
            else:
                row.append("not in the aggregates")
        rows.append(row)
    first = groups[0].aggregates if groups else {}
    rows.sort(key=lambda row: (-first[row[0]]["iqm"][0] if row[0] in first else math.inf, row[0]))
    return ["method", "eval sampler"] + [r.group.label for r in groups], rows


def task_table(r: GroupResult) -> Table:
    rows = [[d["task"], d["method"], d["eval_sampler"], str(d["seeds"]),
             _ci((d["start"], d["start_low"], d["start_high"])),
             _ci((d["score"], d["ci_low"], d["ci_high"])),
             _ci((d["improvement"], d["improvement_low"], d["improvement_high"])),
             _num(d["success_rate"]), _num(d["return_mean"], 3), _num(d["env_steps"], 0), _num(d["grad_steps"], 0),
             _num(d["nfe"], 0), _num(d["wall_s"], 1),
             "=" if d["own_sampler"] == d["eval_sampler"] else f"{d['own_sampler']}: {d['own_score']:.1f}"]
            for d in r.per_task.to_dict("records")]
    return ["task", "method", "eval sampler", "seeds", "pretrained (step 0) [95% CI]", "final [95% CI]",
            "improvement [95% CI]", "success rate", "return", "env steps", "optimizer steps", "nfe", "wall s",
            "final under its own sampler"], rows


def poi_table(r: GroupResult) -> Table:
    names, seeds = sorted(r.group.matrices), r.group.seeds
    rows = [[x] + ["—" if x == y or min(len(seeds[x]), len(seeds[y])) < 2 else _ci(r.poi[(x, y)], 2)
                   for y in names] for x in names]
    return ["P(row > column)"] + names, rows


def _records_table(recs: list[dict], cols: list[str]) -> Table:
    return cols, [[str(d[c]) for c in cols] for d in recs]


def failed_table(df: pd.DataFrame) -> Table:
    f = df[df["status"] != "ok"].sort_values("trial_id", kind="stable")
    rows = [[r.suite, r.budget, r.task, r.method, str(r.seed), str(r.status), (str(r.error or "").strip()
             .splitlines() or [""])[-1][:200]] for r in f.itertuples(index=False)]
    return ["suite", "budget", "task", "method", "seed", "status", "error (last line)"], rows


SCORES = {"common": "each policy family's common evaluation sampler (diffusion: DDPM over all K steps; Gaussian: "
                    "its mean; flow: its noise-free ODE), the same for every method of a family; the per-task "
                    "table shows each method's own beside it",
          "own": "each method's own evaluation sampler (the eval sampler column)"}


def provenance(df: pd.DataFrame, reps: int, seed: int, basis: str = "common") -> list[tuple[str, str]]:
    import matplotlib
    import scipy

    metas = [json.loads(m) for m in sorted(df["meta"].dropna().unique())]
    versions: dict[str, set] = {}
    for m in metas:
        for k, v in (m.get("versions") or {}).items():
            versions.setdefault(k, set()).add(str(v))
    budgets = sorted({json.dumps(m["budget_spec"], sort_keys=True) for m in metas if "budget_spec" in m})
    done = df["finished_at"].dropna().astype(str)
    status = df.drop_duplicates("trial_id")["status"].value_counts().sort_index()
    return [
        ("trials", f"{df['trial_id'].nunique()} ({', '.join(f'{k}: {v}' for k, v in status.items())})"),
        ("budgets", "; ".join(budgets) or ", ".join(sorted(df["budget"].unique()))),
        ("git revisions", ", ".join(sorted({m.get("git_rev") or "?" for m in metas})) or "?"),
        ("versions", "; ".join(f"{k} {'/'.join(sorted(v))}" for k, v in sorted(versions.items())) or "?"),
        ("hardware", "; ".join(sorted({str(m.get("hardware", "?")) for m in metas})) or "?"),
        ("scores", SCORES[basis] if basis == "own" or df["common_score"].notna().any() else
         SCORES["own"] + "; these results predate the common-sampler columns"),
        ("evaluation rule", "; ".join(sorted({str(m["eval_rule"]) for m in metas if "eval_rule" in m})) or "?"),
        ("trials finished", f"{done.min()} to {done.max()}" if len(done) else "?"),
        ("statistics", f"stratified bootstrap, {reps} replicates, seed {seed}, 95% percentile intervals; "
                       f"optimality gap at gamma = {stats.GAMMA:g}; profiles at {analysis.TAU_POINTS} thresholds"),
        ("curves", f"each run interpolated piecewise-linearly onto {analysis.GRID_POINTS} points evenly spaced "
                   "from the smallest first x to the largest last x among a method's runs; a run holds its final "
                   "score after its last evaluation; wall-clock counted from each run's first evaluation"),
        ("report libraries", f"numpy {np.__version__}, scipy {scipy.__version__}, pandas {pd.__version__}, "
                             f"matplotlib {matplotlib.__version__}"),
    ]


def _text(c: Cell) -> str:
    return c[0] if isinstance(c, tuple) else c


def md_table(t: Table) -> str:
    cols, rows = t
    if not rows:
        return "_none_\n"
    esc = lambda s: str(s).replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(map(esc, cols)) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(esc(_text(c)) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def html_table(t: Table, tid: str) -> str:
    cols, rows = t
    if not rows:
        return "<p><em>none</em></p>"
    head = "".join(f"<th onclick=\"sortTable('{tid}',{i})\">{html.escape(c)}</th>" for i, c in enumerate(cols))

    def td(c: Cell) -> str:
        if isinstance(c, tuple):
            return f"<td data-v=\"{c[1]!r}\">{html.escape(c[0])}</td>"
        return f"<td>{html.escape(c)}</td>"

    body = "".join("<tr>" + "".join(td(c) for c in row) + "</tr>" for row in rows)
    return f"<table id=\"{tid}\" class=\"sortable\"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


SORT_JS = """function sortTable(id,c){const t=document.getElementById(id),b=t.tBodies[0],r=[...b.rows];
const d=t.dataset.dir===String(c)?-1:1;t.dataset.dir=d===1?String(c):'';
const k=e=>{const x=e.cells[c];return x.dataset.v!==undefined?parseFloat(x.dataset.v):x.innerText};
r.sort((x,y)=>{const a=k(x),z=k(y);return d*((typeof a==='number'&&typeof z==='number')?a-z:
String(a).localeCompare(String(z)))});r.forEach(e=>b.appendChild(e));}"""
CSS = """body{font-family:sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:.6em 0}
td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}th{background:#eee;cursor:pointer}
tbody tr:nth-child(even){background:#f8f8f8}figure{display:inline-block;margin:.5em;vertical-align:top}
img{max-width:100%}figcaption{font-size:12px;color:#555}"""
INTRO = ("Score: normalized score of each trial's final evaluation (not best-so-far), 0-100. Per (suite, budget), "
         "IQM, mean, median and optimality gap over a (runs x tasks) matrix per method, with 95% "
         "stratified-bootstrap CIs (runs resampled within each task; none with one run per task). Beside the "
         "final IQM: the IQM of the same runs' pretrained scores (env step 0, the shared checkpoint) and of their "
         "improvements (final - pretrained, per run). Rank and verdicts: paired tests, described under each "
         "group's paired comparisons. P(X > Y): Mann-Whitney U / (n m) averaged over tasks, ties count 1/2 "
         "(not shown with one run per task).")


def _sections(df: pd.DataFrame, result: Analysis, figs: list[dict[str, tuple[bytes, bytes]]],
              diagnostics: str | None = None) -> list[tuple]:
    """The report as (kind, payload) items: ("h2"|"h3"|"p", text), ("table", Table, id), ("figs", [(name, png)]),
    ("links", [(text, href)]). First the first screen (report_screen), then the dense tables."""
    out: list[tuple] = report_screen.first_screen(result, figs, diagnostics) if result.groups else []
    if result.groups:
        out += [("h2", "Headline: final IQM per suite"),
                ("p", "Each group's final-score IQM with its 95% CI and rank by paired tests ('-': not ranked: one "
                      "run per task, or did not learn here; details in its section below)."),
                ("table", headline_table(result), "headline")]
    for i, r in enumerate(result.groups):
        g = r.group
        out.append(("h2", f"{g.label}"))
        out.append(("p", f"Tasks: {', '.join(g.tasks)}. Methods: {', '.join(g.methods)}."))
        if g.suite == analysis.ALL_SUITES:
            out.append(("p", "Every suite's tasks in one matrix of normalized scores (success rates on "
                             "manipulation, D4RL-normalized returns / 100 on locomotion); each suite's own "
                             "section follows."))
        out += [("h3", "Aggregates"), ("table", aggregate_table(r), f"agg{i}")]
        few = sorted(m for m, s in g.seeds.items() if len(s) < analysis.MIN_CLAIM_SEEDS)
        if few:
            out.append(("p", f"Fewer than {analysis.MIN_CLAIM_SEEDS} runs per task ({', '.join(few)}): indicative "
                              "only, not enough for a leaderboard claim."))
        if g.excluded:
            out += [("p", "Left out of the aggregates:"),
                    ("table", _records_table(g.excluded, ["method", "reason"]), f"excl{i}")]
        if g.dropped:
            out += [("p", "Runs dropped from the aggregates (kept in the per-task table):"),
                    ("table", _records_table(g.dropped, ["task", "method", "seed", "reason"]), f"drop{i}")]
        out += [("h3", "Paired comparisons"), ("p", report_screen.paired_rules(result.margin)),
                ("p", report_screen.verdict_sentence(r, result.margin)),
                ("p", power_sentence(r.power, len(g.tasks))),
                ("table", report_screen.paired_table(r, result.margin), f"pair{i}")]
        if r.collapsed:
            out += [("h3", "Did not learn here"), ("table", report_screen.collapsed_table(r), f"fell{i}")]
        out += [("h3", "Probability of improvement"), ("table", poi_table(r), f"poi{i}"),
                ("h3", "Per task"), ("table", task_table(r), f"task{i}"),
                ("h3", "Missing runs"), ("p", "(task, method) cells with fewer finished seeds than the group's seeds."),
                ("table", _records_table(g.missing, ["task", "method", "seeds", "expected", "missing_seeds",
                                                     "reason"]), f"miss{i}"),
                ("h3", "Figures"), ("figs", [(n, p) for n, (p, _) in figs[i].items() if not n.endswith("_headline")])]
    out += [("h2", "Failed trials"), ("table", failed_table(df), "failed")]
    sup = result.superseded
    if len(sup):
        out += [("h2", "Superseded trials (same cell, another config hash; the last finished one is used)"),
                ("table", _records_table(sup.astype(str).to_dict("records"), list(sup.columns)), "superseded")]
    return out


def render_md(sections: list[tuple], prov: list[tuple[str, str]], stamp: str) -> str:
    md = ["# diffrl-bench leaderboard", "", f"Generated {stamp}", "", INTRO, ""]
    for item in sections:
        kind = item[0]
        if kind in ("h2", "h3"):
            md += ["#" * int(kind[1]) + " " + item[1], ""]
        elif kind == "p":
            md += [item[1], ""]
        elif kind == "table":
            md += [md_table(item[1])]
        elif kind == "figs":
            md += [f"![{n}](figures/{n}.png) ([SVG](figures/{n}.svg))" for n, _ in item[1]] or ["_none_"]
            md += [""]
        elif kind == "links":
            md += [f"- [{n}]({href})" for n, href in item[1]] + [""]
    md += ["## Provenance", ""] + [f"- {k}: {v}" for k, v in prov]
    return "\n".join(md) + "\n"


def render_html(sections: list[tuple], prov: list[tuple[str, str]], stamp: str) -> str:
    body = [f"<h1>diffrl-bench leaderboard</h1>\n<p>Generated {html.escape(stamp)}</p>",
            f"<p>{html.escape(INTRO)} Click a column header to sort.</p>"]
    for item in sections:
        kind = item[0]
        if kind in ("h2", "h3", "p"):
            body.append(f"<{kind}>{html.escape(item[1])}</{kind}>")
        elif kind == "table":
            body.append(html_table(item[1], item[2]))
        elif kind == "links":
            body.append("<ul>" + "".join(f"<li><a href=\"{html.escape(h)}\">{html.escape(n)}</a></li>"
                                         for n, h in item[1]) + "</ul>")
        elif kind == "figs":
            body.append("".join(f"<figure><img alt=\"{html.escape(n)}\" src=\"data:image/png;base64,"
                                f"{base64.b64encode(p).decode()}\"><figcaption>{html.escape(n)}</figcaption></figure>"
                                for n, p in item[1]) or "<p><em>none</em></p>")
    body.append("<h2>Provenance</h2><ul>" + "".join(f"<li>{html.escape(k)}: {html.escape(v)}</li>"
                                                     for k, v in prov) + "</ul>")
    return ("<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>diffrl-bench leaderboard</title>\n"
            f"<style>{CSS}</style>\n<script>{SORT_JS}</script></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def _json_safe(v):
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return _json_safe(float(v))
    return v


def write_numbers(out_dir: Path, result: Analysis, reps: int, seed: int) -> None:
    rows = analysis.long_rows(result)
    cols = ["section", "suite", "budget", "method", "versus", "task", "metric", "x", "estimate", "ci_low", "ci_high",
            "n_runs", "n_tasks"]
    frame = pd.DataFrame(rows, columns=cols)
    frame.to_csv(out_dir / "aggregates.csv", index=False, float_format="%.10g")
    groups = [{"suite": r.group.suite, "budget": r.group.budget, "tasks": r.group.tasks,
               "methods": r.group.methods, "seeds_used": r.group.seeds, "ranks_paired": r.ranks,
               "pairs": [dataclasses.asdict(q) for q in r.pairs], "power": r.power, "collapsed": r.collapsed,
               "excluded": r.group.excluded, "dropped": r.group.dropped, "missing": r.group.missing}
              for r in result.groups]
    doc = {"settings": {"reps": reps, "seed": seed, "level": stats.LEVEL, "gamma": stats.GAMMA,
                        "paired": {"test": "two-sided paired t, Holm over the group's pairs", "alpha": ALPHA,
                                   "equivalence": "TOST, Holm", "margin": result.margin, "power": POWER},
                        "bootstrap": "stratified over runs within tasks; percentile intervals",
                        "grid_points": analysis.GRID_POINTS, "tau_points": analysis.TAU_POINTS},
           "groups": _json_safe(groups), "rows": [{k: _json_safe(v) for k, v in row.items()} for row in rows]}
    (out_dir / "aggregates.json").write_text(json.dumps(doc, indent=1, sort_keys=True, default=_json_safe) + "\n")


def generate(results_dirs: Path | list[Path], out_dir: Path, reps: int = stats.DEFAULT_REPS,
             seed: int = stats.DEFAULT_SEED, basis: str = "common", margin: float = MARGIN) -> dict[str, Path]:
    """Write the report for one or more results directories (merged, see `bench.results.load_many`);
    -> {"markdown", "html", "csv", "json", "figures"} paths."""
    if int(reps) < 1:
        raise UserError(f"--reps must be a positive integer, got {reps}")
    dirs = [Path(d) for d in (results_dirs if isinstance(results_dirs, list | tuple) else [results_dirs])]
    df = res.load_many(dirs)
    if not len(df):
        raise UserError(f"no results in {', '.join(map(str, dirs))}; run `bench run` first or pass --results DIR")
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    if basis not in analysis.SCORE_BASES:
        raise UserError(f"--scores {basis}: accepted: {', '.join(analysis.SCORE_BASES)}")
    result = analysis.analyze(df, int(reps), int(seed), basis, float(margin))

    from bench.plots import group_figures

    figs = []
    for r in result.groups:
        prefix = f"{_slug(r.group.suite)}_{_slug(r.group.budget)}_"
        named = {prefix + n: v for n, v in group_figures(r).items()}
        for n, (png, svg) in named.items():
            (fig_dir / f"{n}.png").write_bytes(png)
            (fig_dir / f"{n}.svg").write_bytes(svg)
        figs.append(named)
    write_numbers(out_dir, result, int(reps), int(seed))
    from bench.curves import load_curves
    from bench.diagnostics import write_page

    curves = [load_curves(d) for d in dirs]
    curves = [c for c in curves if len(c)]
    diagnostics = write_page(pd.concat(curves, ignore_index=True) if curves else pd.DataFrame(), out_dir)
    link = next((p.name for p in diagnostics if p.suffix == ".html"), None)
    sections, prov = _sections(df, result, figs, link), provenance(df, int(reps), int(seed), basis)
    videos = [(v.name, os.path.relpath(v, out_dir)) for d in dirs for v in sorted((d / "videos").glob("*.mp4"))]
    if videos:  # written by `bench eval --video <results>/videos`
        sections += [("h2", "Videos"), ("links", videos)]
    stamp = datetime.now(UTC).isoformat(timespec="seconds")
    (out_dir / "leaderboard.md").write_text(render_md(sections, prov, stamp))
    (out_dir / "leaderboard.html").write_text(render_html(sections, prov, stamp))
    return {"markdown": out_dir / "leaderboard.md", "html": out_dir / "leaderboard.html",
            "csv": out_dir / "aggregates.csv", "json": out_dir / "aggregates.json", "figures": fig_dir,
            "diagnostics": diagnostics}
