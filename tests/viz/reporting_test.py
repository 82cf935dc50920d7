"""Tests of the table builders of mpnet_jax.viz.reporting on hand-made records."""

import pytest

from mpnet_jax.viz import reporting


def _record(method, rho, steps, split, length):
  return {
    "method": method,
    "rho": rho,
    "adapt_steps": steps,
    "split": split,
    "path_length": length,
    "path_length_resampled": length + 1,
    "l2": 2 * length,
    "collision_rate_gamma0": 0.5,
    "exact_collision_rate": 0.25,
    "reached_rate": 1.0,
  }


RECORDS = [
  _record("PNet", rho, 0, split, 10.0) for rho in (0.5, 1.0) for split in ("seen", "unseen")
] + [
  _record("Adapted PNet", 0.5, 5, "seen", 9.0),
  _record("Adapted PNet", 1.0, 5, "unseen", 8.0),
  _record("FOMAML", 1.0, 5, "seen", 7.0),
  _record("FOMAML", 1.0, 5, "unseen", 6.0),
]


def test_markdown_tables_rows_are_methods_and_columns_rho_by_split():
  md = reporting.markdown_tables(RECORDS, metric_names=[("path_length", "Path length")])
  lines = md.strip().splitlines()
  assert lines[0] == "### Path length"
  assert lines[2] == "| Method | rho=0.5 seen | rho=0.5 unseen | rho=1 seen | rho=1 unseen |"
  assert "| PNet | 10.000 | 10.000 | 10.000 | 10.000 |" in lines
  # Missing cells stay empty instead of shifting the columns.
  assert "| Adapted PNet w/ 5 adapt steps | 9.000 |  |  | 8.000 |" in lines
  assert "| FOMAML w/ 5 adapt steps |  |  | 7.000 | 6.000 |" in lines


def test_summary_table_one_row_per_method_and_split_at_one_rho():
  md = reporting.summary_table(RECORDS, 1.0)
  lines = md.strip().splitlines()
  assert lines[0] == "### Summary at rho = 1"
  assert lines[2].startswith(
    "| Method | split | Path length | Path length (spline) | L2 to expert |"
  )
  body = lines[4:]
  assert body == [
    "| PNet | seen | 10.000 | 11.000 | 20.000 | 0.500 | 0.250 | 1.000 |",
    "| FOMAML w/ 5 adapt steps | seen | 7.000 | 8.000 | 14.000 | 0.500 | 0.250 | 1.000 |",
    "| PNet | unseen | 10.000 | 11.000 | 20.000 | 0.500 | 0.250 | 1.000 |",
    "| Adapted PNet w/ 5 adapt steps | unseen | 8.000 | 9.000 | 16.000 | 0.500 | 0.250 | 1.000 |",
    "| FOMAML w/ 5 adapt steps | unseen | 6.000 | 7.000 | 12.000 | 0.500 | 0.250 | 1.000 |",
  ]
  with pytest.raises(ValueError, match="rho=2"):
    reporting.summary_table(RECORDS, 2.0)
