"""`bench report`: leaderboard (Markdown + one self-contained HTML), learning curves, CSV of numbers.

Scores are the suites' normalized scores of each trial's *final* evaluation (not best-so-far).
Intervals over seeds are 95% Student-t intervals of the mean.
"""

from __future__ import annotations

import base64
import html
import io
import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from bench import results as res
from bench.errors import UserError


def mean_ci(x: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """x (n,) -> (mean, low, high); for n = 1 the interval is the point."""
    x = np.asarray(x, dtype=np.float64)
    m = float(x.mean())
    if len(x) < 2:
        return m, m, m
    half = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
    return m, m - half, m + half


def final_scores(df: pd.DataFrame) -> pd.DataFrame:
    """One row per ok trial: its last evaluation."""
    ok = df[df["status"] == "ok"]
    return ok.sort_values("eval_index").groupby("trial_id", sort=True).tail(1)


def per_task_table(final: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (suite, task, method, budget), g in final.groupby(["suite", "task", "method", "budget"], sort=True):
        m, lo, hi = mean_ci(g["normalized_score"].to_numpy())
        rows.append({"suite": suite, "task": task, "method": method, "budget": budget, "seeds": len(g),
                     "score": m, "ci_low": lo, "ci_high": hi,
                     "success_rate": g["success_rate"].mean(), "return_mean": g["return_mean"].mean(),
                     "env_steps": int(g["env_steps"].mean()), "nfe": float(g["nfe"].mean())})
    return pd.DataFrame(rows)


def leaderboard(final: pd.DataFrame) -> pd.DataFrame:
    """Per suite and method: mean over tasks of the per-seed normalized score, CI over seeds."""
    rows = []
    for (suite, method, budget), g in final.groupby(["suite", "method", "budget"], sort=True):
        per_seed = g.groupby("seed")["normalized_score"].mean().to_numpy()
        m, lo, hi = mean_ci(per_seed)
        rows.append({"suite": suite, "method": method, "budget": budget, "tasks": g["task"].nunique(),
                     "seeds": len(per_seed), "score": m, "ci_low": lo, "ci_high": hi})
    board = pd.DataFrame(rows)
    if len(board):
        board = board.sort_values(["suite", "score"], ascending=[True, False], kind="stable")
        board["rank"] = _ranks(board)
    return board


def _ranks(board: pd.DataFrame) -> list[str]:
    """Rank k where the CI separates a method from all better ones; '=' marks a tie by overlap."""
    out = []
    for _, g in board.groupby("suite", sort=False):
        rank, prev_low = 0, None
        for _, row in g.iterrows():
            if prev_low is None or row["ci_high"] < prev_low:
                rank += 1
                out.append(str(rank))
                prev_low = row["ci_low"]
            else:
                out.append(f"={rank}")
                prev_low = min(prev_low, row["ci_low"])
    return out


def _curve_figure(df: pd.DataFrame, suite: str, task: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.4), dpi=100)
    ok = df[(df["status"] == "ok") & (df["suite"] == suite) & (df["task"] == task)]
    for method, g in ok.groupby("method", sort=True):
        pts = g.groupby("eval_index").agg(steps=("env_steps", "mean"), **{"s": ("normalized_score", list)})
        ms = np.array([mean_ci(np.array(v)) for v in pts["s"]])
        ax.plot(pts["steps"], ms[:, 0], label=method)
        ax.fill_between(pts["steps"], ms[:, 1], ms[:, 2], alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel("normalized score")
    ax.set_title(f"{suite} / {task}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _fmt(df: pd.DataFrame) -> pd.DataFrame:
    out = df.copy()
    for c in out.columns:
        if out[c].dtype.kind == "f":
            out[c] = out[c].map(lambda v: f"{v:.2f}")
    return out


def _md_table(df: pd.DataFrame) -> str:
    if not len(df):
        return "_none_\n"
    df = _fmt(df)
    lines = ["| " + " | ".join(df.columns) + " |", "|" + "---|" * len(df.columns)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def _html_table(df: pd.DataFrame, tid: str) -> str:
    if not len(df):
        return "<p><em>none</em></p>"
    df = _fmt(df)
    head = "".join(f"<th onclick=\"sortTable('{tid}',{i})\">{html.escape(str(c))}</th>"
                   for i, c in enumerate(df.columns))
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row) + "</tr>"
                   for row in df.itertuples(index=False))
    return f"<table id='{tid}' class='sortable'><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


SORT_JS = """function sortTable(id,c){const t=document.getElementById(id),b=t.tBodies[0],r=[...b.rows];
const d=t.dataset.dir===String(c)?-1:1;t.dataset.dir=d===1?String(c):'';
r.sort((x,y)=>{const a=x.cells[c].innerText,z=y.cells[c].innerText,na=parseFloat(a),nz=parseFloat(z);
return d*((isNaN(na)||isNaN(nz))?a.localeCompare(z):na-nz)});r.forEach(e=>b.appendChild(e));}"""


def generate(results_dir: Path, out_dir: Path) -> dict[str, Path]:
    df = res.load(Path(results_dir))
    if not len(df):
        raise UserError(f"no results in {results_dir}; run `bench run` first or pass --results DIR")
    out_dir = Path(out_dir)
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    final = final_scores(df)
    tasks_tbl, board = per_task_table(final), leaderboard(final)
    failed = df[df["status"] != "ok"][["suite", "task", "method", "seed", "budget", "error"]].copy()
    failed["error"] = failed["error"].map(lambda e: str(e).splitlines()[0] if e else "")
    meta = json.loads(df["meta"].dropna().iloc[0]) if df["meta"].notna().any() else {}
    prov = {"git revisions": ", ".join(sorted({json.loads(m).get("git_rev", "") or "?" for m in df["meta"].dropna()})),
            "budgets": ", ".join(sorted(df["budget"].unique())), "versions": json.dumps(meta.get("versions", {})),
            "hardware": meta.get("hardware", "?"), "trials": str(df["trial_id"].nunique())}
    figs = {}
    for suite, task in sorted(set(zip(df["suite"], df["task"]))):
        png = _curve_figure(df, suite, task)
        name = f"curve_{suite}_{task}.png"
        (out_dir / "figures" / name).write_bytes(png)
        figs[name] = png
    tasks_tbl.to_csv(out_dir / "per_task.csv", index=False)
    board.to_csv(out_dir / "leaderboard.csv", index=False)
    stamp = datetime.now(UTC).isoformat(timespec="seconds")

    md = ["# diffrl-bench leaderboard", "", f"Generated {stamp}.", "",
          "Final-evaluation normalized score (success rate x 100, or D4RL-style normalized return), "
          "mean over tasks per seed, 95% t-interval over seeds. Ranks only where intervals separate.", "",
          "## Leaderboard", "", _md_table(board), "## Per task", "", _md_table(tasks_tbl),
          "## Failed trials", "", _md_table(failed), "## Learning curves", ""]
    md += [f"![{n}](figures/{n})" for n in figs]
    md += ["", "## Provenance", ""] + [f"- {k}: {v}" for k, v in prov.items()]
    (out_dir / "leaderboard.md").write_text("\n".join(md) + "\n")

    imgs = "".join(f"<figure><img alt='{n}' src='data:image/png;base64,{base64.b64encode(p).decode()}'>"
                   f"<figcaption>{n}</figcaption></figure>" for n, p in figs.items())
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>diffrl-bench leaderboard</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px}}th{{background:#eee;cursor:pointer}}
figure{{display:inline-block;margin:0.5em}}</style><script>{SORT_JS}</script></head><body>
<h1>diffrl-bench leaderboard</h1><p>Generated {stamp}. Final-evaluation normalized score, mean over tasks per
seed, 95% t-interval over seeds; ranks only where intervals separate. Click a header to sort.</p>
<h2>Leaderboard</h2>{_html_table(board, "board")}<h2>Per task</h2>{_html_table(tasks_tbl, "tasks")}
<h2>Failed trials</h2>{_html_table(failed, "failed")}<h2>Learning curves</h2>{imgs}
<h2>Provenance</h2><ul>{"".join(f"<li>{html.escape(k)}: {html.escape(v)}</li>" for k, v in prov.items())}</ul>
</body></html>"""
    (out_dir / "leaderboard.html").write_text(page)
    return {"markdown": out_dir / "leaderboard.md", "html": out_dir / "leaderboard.html"}
