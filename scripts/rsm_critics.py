"""RSM's learned critics against the toy bandit's true Q, during a `quick` RSM trial on toy/bandit (seed 0).

A bandit episode is one env step, so the true Q of (s, chunk) is reward_scale x r(s, first action). Every
`--every` env steps after the warm-up this measures, on 256 replay rows and on the 64 candidates per row that
RSM's policy loss weighs (the same construction as `RSM.reweighted_loss`):
- at the data: the critics' RMSE and correlation against the true Q;
- at the candidates: the learned and true Q's means, the learned Q's correlation with the true Q within
  each row (across its candidates: what the softmax weights read), and the true Q of the loss's target
  under the learned weights, under the true Q's weights and under uniform weights.
The measurement draws from a copy of the trial's generator state and restores it, so the trial runs as it
would without it. Runs are appended to docs/notes/rsm-critics.json; the table in docs/notes/rsm-critics.md is
written from it (tests/test_docs.py keeps the two equal).

    .venv/bin/python scripts/rsm_critics.py                      # the toy preset (utd 0.01)
    .venv/bin/python scripts/rsm_critics.py --set rsm.utd=0.2    # the reference's updates per transition
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import bench  # noqa: F401  (first: the kernels as a trial runs them)

OUT = Path(__file__).resolve().parent.parent / "docs" / "notes" / "rsm-critics"
FIELDS = [("env_steps", "env steps", "{:,}"), ("updates", "updates", "{:,}"),
          ("data_corr", "corr. at data", "{:.2f}"), ("data_rmse", "RMSE at data", "{:.3f}"),
          ("cand_true_q", "true Q at candidates", "{:.3f}"), ("cand_learned_q", "learned Q at candidates", "{:.3f}"),
          ("cand_row_corr", "corr. within a row", "{:+.2f}"), ("target_learned_w", "target: learned weights", "{:.3f}"),
          ("target_true_w", "target: true weights", "{:.3f}"), ("target_uniform", "target: uniform", "{:.3f}")]


def measure(m, ctx, true_q, rows: int = 256) -> dict:
    """One measurement of the method's critics (see the module doc); the trial's generator is restored."""
    import torch

    from bench import combine_q

    g, state = ctx.generator, ctx.generator.get_state()
    with torch.no_grad():
        b = m.replay.sample(rows, g)
        q_data, tq_data = combine_q(m.critic(b.obs, b.act.flatten(1))).double(), true_q(b.obs, b.act.flatten(1))
        M = m.cfg.candidates
        *_, cand = m.candidates(m.best_of(b.obs, None))
        obs_wide, cand = b.obs.repeat_interleave(M, 0), m.executed(cand)
        lq = combine_q(m.critic(obs_wide, cand)).double().view(rows, M)
        tq = true_q(obs_wide, cand).view(rows, M)
    g.set_state(state)
    scale = m.cfg.weight_scale / m.temperature.alpha.item()
    w_learned, w_true = torch.softmax(lq * scale, 1), torch.softmax(tq * scale, 1)
    spread = tq.std(1) > 1e-3  # rows whose candidates differ in true Q
    lc, tc = lq - lq.mean(1, keepdim=True), tq - tq.mean(1, keepdim=True)
    row_corr = (lc * tc).sum(1) / (lc.norm(dim=1) * tc.norm(dim=1) + 1e-12)
    dc, dt = q_data - q_data.mean(), tq_data - tq_data.mean()
    return {"env_steps": ctx.counters.env_steps, "updates": m.updates,
            "data_corr": float((dc * dt).sum() / (dc.norm() * dt.norm() + 1e-12)),
            "data_rmse": float(((q_data - tq_data) ** 2).mean().sqrt()),
            "cand_true_q": float(tq.mean()), "cand_learned_q": float(lq.mean()),
            "cand_row_corr": float(row_corr[spread].mean()), "rows_with_spread": int(spread.sum()),
            "target_learned_w": float((w_learned * tq).sum(1).mean()),
            "target_true_w": float((w_true * tq).sum(1).mean()), "target_uniform": float(tq.mean(1).mean())}


def run(sets: dict[str, str], steps: int, every: int) -> list[dict]:
    import numpy as np
    import torch

    from bench.spec import TrialSpec
    from bench.trial import build_method
    from suites.toy import bandit_reward

    torch.set_num_threads(1)
    m, ctx = build_method(TrialSpec("toy", "bandit", "rsm", 0, "quick", tuple(sorted(sets.items()))))
    norm, da = ctx.normalizer, ctx.normalizer.act_low.numel()

    def true_q(obs, executed):  # executed (B, act_steps * Da); a bandit episode is its first action
        raw = ((obs + 1) / 2 * (norm.obs_high - norm.obs_low) + norm.obs_low).double().numpy()
        act = np.clip(norm.unact(executed.view(len(executed), -1, da)[:, 0]).double().numpy(), -1, 1)
        return torch.as_tensor(m.cfg.reward_scale * bandit_reward(raw, act))

    rows, due = [], every
    while ctx.counters.env_steps < steps:
        m.train_iteration()
        if ctx.counters.env_steps >= due and not m.warming_up():
            rows.append(measure(m, ctx, true_q))
            print(json.dumps(rows[-1]), flush=True)
            due += every
    ctx.env.close()
    return rows


def table(runs: list[dict]) -> str:
    """docs/notes/rsm-critics.md from the json's runs."""
    lines = ["# RSM's learned critics against the true Q (generated by scripts/rsm_critics.py)", "",
             "toy/bandit, `quick`, seed 0; 256 replay rows and their 64 candidates per measurement. \"target\": the",
             "true Q of the policy loss's target, the candidates weighted by the softmax of the learned Q, of the",
             "true Q, or uniformly.", ""]
    for r in runs:
        sets = ", ".join(f"`{k}={v}`" for k, v in sorted(r["settings"].items())) or "the toy preset"
        lines += [f"## {sets}", "", "| " + " | ".join(h for _, h, _ in FIELDS) + " |", "|" + "---|" * len(FIELDS)]
        lines += ["| " + " | ".join(f.format(row[k]) for k, _, f in FIELDS) + " |" for row in r["rows"]]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", action="append", default=[], help="rsm.* overrides, as bench run's --set")
    ap.add_argument("--steps", type=int, default=24_000)
    ap.add_argument("--every", type=int, default=2_000)
    ap.add_argument("--tables-only", action="store_true", help="rewrite the table from the json")
    a = ap.parse_args()
    path = OUT.with_suffix(".json")
    runs = json.loads(path.read_text()) if path.exists() else []
    if not a.tables_only:
        sets = dict(s.split("=", 1) for s in a.set)
        rows = run(sets, a.steps, a.every)
        runs = [r for r in runs if r["settings"] != sets] + [{"settings": sets, "steps": a.steps, "rows": rows}]
        path.write_text(json.dumps(runs, indent=1) + "\n")
    OUT.with_suffix(".md").write_text(table(runs))


if __name__ == "__main__":
    main()
