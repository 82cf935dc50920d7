"""MPNet's rows of a benchmark workdir on the first 20 problems of each family, per config.

    PYTHONPATH=. .venv/bin/python experiments/results/panda_small_study/session18/rows_compare.py \
      DIR/results/mbm_mpnet_rows.jsonl

Groups `mbm_mpnet_rows.jsonl`'s rows by (config hash, planner, model), so runs
of one workdir with different planner budgets compare on the same problems,
and prints the solved counts of the training and held-out families, the
median seconds over solved problems (adaptation included), the mean motion
checks and the mean cost of solved problems.
"""

import collections
import json
import sys

import numpy as np

from experiments.configs import panda

HELD_OUT = set(panda.SMALL_HELD_OUT)


def main(path: str) -> None:
  groups = collections.defaultdict(dict)
  with open(path) as f:
    for line in f:
      r = json.loads(line)
      if r["index"] > 20 or not r["valid"]:
        continue
      groups[(r["settings"]["config"][:8], r["planner"], r["model"])][(r["family"], r["index"])] = r
  for g, d in sorted(groups.items()):
    v = list(d.values())
    train = [r for r in v if r["family"] not in HELD_OUT]
    held = [r for r in v if r["family"] in HELD_OUT]
    ok = [r for r in v if r["ok"]]
    median = np.median([r["time_s"] + r["adapt_s"] for r in ok]) if ok else float("nan")
    cost = np.mean([r["cost"] for r in ok]) if ok else float("nan")
    print(
      g, len(v),
      f"training {sum(r['ok'] for r in train)} / {len(train)}",
      f"held-out {sum(r['ok'] for r in held)} / {len(held)}",
      f"median s {median:.3f}",
      f"motion checks {np.mean([r['motion_checks'] for r in v]):.0f}",
      f"cost {cost:.2f}",
    )  # fmt: skip


if __name__ == "__main__":
  main(sys.argv[1])
