"""NR success against replanning rounds and motion checks, from `nr_replans.jsonl`.

python experiments/results/panda_small_study/session17/plot_replans.py
"""

import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
  with open(os.path.join(HERE, "nr_replans.jsonl")) as f:
    rows = sorted((json.loads(line) for line in f), key=lambda r: r["planner"]["num_replans"])
  rounds = [r["planner"]["num_replans"] for r in rows]
  fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
  for ax, x, label in (
    (axes[0], rounds, "replanning rounds (planner.num_replans)"),
    (axes[1], [r["mean_motion_checks"] for r in rows], "motion checks per problem (mean)"),
  ):
    ax.plot(x, [r["training"] for r in rows], "o-", label="training families (499)")
    ax.plot(x, [r["held_out"] for r in rows], "s-", label="held-out families (200)")
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xlabel(label)
    ax.set_ylabel("NR success")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
  axes[0].set_xticks(rounds)
  axes[1].set_xticks([250, 500, 1000, 2000, 3000])
  axes[1].axvline(514, color="gray", ls="--", lw=1)
  axes[1].text(530, 0.9, "RRT-Connect's\n514", fontsize=8, color="gray", va="top")
  axes[0].legend(fontsize=8, loc="upper left")
  fig.suptitle("MPNet NR with PNet on MotionBenchMaker's 700 problems (panda.py:small)")
  for ext in ("png", "pdf"):
    fig.savefig(os.path.join(HERE, f"nr_vs_replans.{ext}"), dpi=120)


if __name__ == "__main__":
  main()
