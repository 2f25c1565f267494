"""Tests of scripts/ablation_report.py: the verdict rule and the rendering of a study's table."""

import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "scripts"))

import ablation_report  # noqa: E402


def cell(*values):
  mean = sum(values) / len(values)
  std = (sum((v - mean) ** 2 for v in values) / (len(values) - 1)) ** 0.5 if len(values) > 1 else 0
  return {"n": len(values), "mean": mean, "std": std, "min": min(values), "max": max(values)}


def test_verdict_rule():
  base = cell(10.0, 12.0)
  assert ablation_report.verdict(cell(13.0, 14.0), base, +2.0) == "holds"
  assert ablation_report.verdict(cell(7.0, 9.0), base, -2.0) == "holds"
  assert ablation_report.verdict(cell(13.0, 14.0), base, -2.0) == "reversed"
  assert ablation_report.verdict(cell(11.0, 14.0), base, +2.0) == "within spread"
  assert ablation_report.verdict(cell(12.0, 14.0), base, +2.0) == "within spread"  # touching
  assert ablation_report.verdict(None, base, +2.0) == "not run yet"
  assert ablation_report.verdict(cell(13.0, 14.0), base, 0.0) == "paper: equal"


def row(m5, m10, angle):
  metrics = {"5deg2cm": {"mean": m5}, "10deg5cm": {"mean": m10}, "IoU75": {"mean": m5}}
  return {"evaluated_seeds": list(range(m5["n"])), "metrics": metrics | {"nocs_angle_deg": angle}}


def test_rendered_table_reads_the_study_numbers(tmp_path, capsys):
  rows = {
    "base": row(cell(14.0, 15.0), cell(37.0, 38.0), {"mean": cell(24.0, 24.5)}),
    "loss.name=l2": row(cell(10.0, 11.0), cell(37.5, 39.0), {"mean": cell(25.0, 26.0)}),
    "model.num_layers=0": row(cell(16.0, 17.0), cell(20.0, 21.0), {"mean": cell(40.0, 41.0)}),
  }
  (tmp_path / "table.json").write_text(json.dumps({"splits": {"test": rows}}))
  assert ablation_report.main([str(tmp_path)]) == 0
  text = capsys.readouterr().out
  l2 = next(line for line in text.splitlines() if line.startswith("| L2 |"))
  # Paper: L2 is 4.0 below hyperbolic L2 at 5deg2cm (holds here) and 5.0 at 10deg5cm (overlap).
  assert "10.5 ± 0.7 (10.0–11.0)" in l2 and "holds (-4.0); within spread (-5.0)" in l2
  l0 = next(line for line in text.splitlines() if line.startswith("| 0 |"))
  assert "reversed (-32.9); holds (-20.0)" in l0 and "40.50 ± 0.71" in l0
  assert "| Smooth L1 | 0 |" in text and "not in this study" in text
  assert ablation_report.main([str(tmp_path), "--split", "hard"]) == 2


def test_tables_option_prints_the_named_tables_and_their_orderings(tmp_path, capsys):
  rows = {
    "base": row(cell(14.0, 15.0), cell(37.0, 38.0), {"mean": cell(24.0, 24.5)}),
    "model.grid=equirectangular": row(cell(9.0, 10.0), cell(30.0, 31.0), {"mean": cell(26, 27)}),
    "model.grid=super_fibonacci": row(cell(11.0, 12.0), cell(33.0, 34.0), {"mean": cell(25, 26)}),
  }
  (tmp_path / "table.json").write_text(json.dumps({"splits": {"test": rows}}))
  assert ablation_report.main([str(tmp_path), "--tables", "grid"]) == 0
  text = capsys.readouterr().out
  assert [line for line in text.splitlines() if line.startswith("### ")] == [
    "### Spherical grid (the paper's grid ablation table)",
    "### Orderings between two variants",
  ]
  # HEALPix > equirectangular by 2.5 in the paper: holds, ranges apart; the one pair shown is
  # the grid's (11.5 vs 9.5, the paper's 56.5 vs 55.7: holds).
  assert "holds (-2.5); holds (-4.6)" in text
  assert "| Super-Fibonacci > equirectangular (56.5 vs 55.7) | 11.5 vs 9.5 | holds |" in text
  assert "Hyperbolic L1 > L1" not in text
  assert ablation_report.main([str(tmp_path), "--tables", "grid,nope"]) == 2
  assert "unknown ['nope']" in capsys.readouterr().err


def seeded(values: dict) -> dict:
  """A table cell with its per-seed values, as the study writes it."""
  return cell(*values.values()) | {"values": {str(k): v for k, v in values.items()}}


def test_paired_verdict_counts_seeds_with_the_papers_sign():
  base = {"1": 10.0, "2": 20.0, "3": 30.0}
  # Ranges overlap (within spread), but every seed is below its own base seed.
  row = {"1": 9.0, "2": 18.0, "3": 27.5}
  assert ablation_report.verdict(seeded(row), seeded(base), -1.0) == "within spread"
  assert ablation_report.paired_verdict(row, base, -1.0) == "-1.8, holds (3/3)"
  assert ablation_report.paired_verdict(row, base, +1.0) == "-1.8, reversed (3/3)"
  mixed = {"1": 11.0, "2": 18.0, "3": 30.0}  # +1, -2, 0: the zero counts for neither sign
  assert ablation_report.paired_verdict(mixed, base, +1.0) == "-0.3, mixed (1/3)"
  # Only the seeds both rows ran are paired.
  assert ablation_report.paired_verdict({"2": 21.0, "4": 0.0}, base, +1.0) == "+1.0, holds (1/1)"
  assert ablation_report.paired_verdict({}, base, +1.0) == "not run yet"


def test_rendered_table_has_the_paired_column(tmp_path, capsys):
  m = {
    "IoU75": {"mean": seeded({1: 1.0, 2: 1.0})},
    "nocs_angle_deg": {"mean": seeded({1: 20, 2: 21})},
  }
  rows = {
    "base": {"evaluated_seeds": [1, 2], "metrics": m | {
      "5deg2cm": {"mean": seeded({1: 10.0, 2: 20.0})},
      "10deg5cm": {"mean": seeded({1: 30.0, 2: 40.0})},
    }},
    "loss.name=l2": {"evaluated_seeds": [1, 2], "metrics": m | {
      "5deg2cm": {"mean": seeded({1: 8.0, 2: 19.0})},
      "10deg5cm": {"mean": seeded({1: 31.0, 2: 39.0})},
    }},
  }  # fmt: skip
  (tmp_path / "table.json").write_text(json.dumps({"splits": {"test": rows}}))
  assert ablation_report.main([str(tmp_path), "--tables", "loss"]) == 0
  l2 = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| L2 |"))
  # Paper: L2 below hyperbolic L2 on both; here -2, -1 (holds) and +1, -1 (mixed).
  assert l2.endswith(
    "| within spread (-4.0); within spread (-5.0) | -1.5, holds (2/2); +0.0, mixed (1/2) |"
  )
