"""The gradient study (`experiments.gradient_study`) on a pre-trained tiny PNet."""

import json
import os

import numpy as np

from experiments import gradient_study
from experiments.configs import simple2d


def test_merged_resampling_makes_f32_agree_with_f64_and_soft_min_bounds_second_order(tmp_path):
  cfg = simple2d.get_config("tiny")
  cfg.data.num_workers = 1
  cfg.enet.epochs = 5  # The encodings only need to exist; PNet gets its 30 tiny epochs.
  cfg.meta.update(tasks_per_step=1, paths_per_task=4)
  wd = str(tmp_path)
  settings = gradient_study.SETTINGS[:2]  # Merged waypoints: hard min, soft min.
  assert [s.merge_fraction for s in settings] == [None, None]
  assert [s.temperature for s in settings] == [0.0, 0.1]
  rows = gradient_study.run(cfg, wd, prepare=True, settings=settings)
  for r in rows:
    # The bar: f32 within about 1e-2 of the f64 reference, at both orders.
    assert r["g1_f32_vs_f64"] < 1e-2 and r["g2_f32_vs_f64"] < 1e-2, r
    np.testing.assert_allclose(r["ratio_f32"], r["ratio_f64"], rtol=2e-2)
    assert r["g1_f32"] > 0 and np.isfinite(r["g2_f32"])
  soft = rows[1]
  assert soft["ratio_f64"] < 2.0, soft  # A real but bounded second-order correction.
  with open(os.path.join(wd, "results", "gradient_study.json")) as f:
    saved = json.load(f)
  assert saved["records"] == rows and saved["config"]["rollout"]["merge_fraction"] == 0.25
  with open(os.path.join(wd, "results", "gradient_study.md")) as f:
    md = f.read()
  assert md.count("\n") == 2 + len(rows) and settings[1].name in md
