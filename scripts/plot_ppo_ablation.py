"""Draws docs/notes/ppo-scratch-vs-sb3-fixed.png from docs/notes/ppo-scratch-vs-sb3-ablations.csv: PPO from
scratch with raw observations (the code on main), SB3 PPO, and the harness before the fix, 5 seeds each,
on Hopper-v5."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

d = pd.read_csv("docs/notes/ppo-scratch-vs-sb3-ablations.csv")
fig, ax = plt.subplots(figsize=(7, 4))
for variant, label, color in [("ours+rawobs", "gaussian_ppo init=scratch (raw observations, as on main)", "C0"),
                              ("sb3", "SB3 PPO", "C1"), ("ours", "before the fix (observations / 10)", "C7")]:
    g = d[d.variant == variant]
    grid = np.arange(0, 200_001, 10_000)
    curves = np.array([np.interp(grid, h.env_steps, h.return_mean) for _, h in g.groupby("seed")])
    for c in curves:
        ax.plot(grid, c, color=color, alpha=0.2, lw=0.8)
    ax.plot(grid, curves.mean(0), color=color, lw=2, label=f"{label} ({len(curves)} seeds)")
ax.set_xlabel("env steps")
ax.set_ylabel("evaluation return (10 episodes, mean action)")
ax.set_title("Hopper-v5, PPO from scratch: ours vs SB3")
ax.legend(fontsize=7, loc="upper left")
fig.tight_layout()
fig.savefig("docs/notes/ppo-scratch-vs-sb3-fixed.png", dpi=110, metadata={"Software": None})
