"""Tests of scripts/invariance_table.py: a study's equivariance reports tabled over seeds."""

import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "scripts"))

import invariance_table  # noqa: E402


def figure(median):
  return {"count": 8, "max": 180.0, "mean": median + 1.0, "median": median, "p90": 170.0}


def write_report(root, variant, seed, rot, nocs, render_eq, grid=("healpix", 192)):
  every = {"rotation_deg": figure(rot), "rotation_all_pairs_deg": figure(rot - 2.0),
           "anchor:nocs": figure(nocs)}
  # A category's entry must never be read for the row (only "all").
  summary = {
    "grid": {"name": grid[0], "cells": grid[1], "symmetries": ["identity"]},
    "haar": {"all": every, "mug": {"rotation_deg": figure(999.0)}},
    "symmetries": {"all": every},
    "render": {"all": {"equivariance_deg": figure(render_eq), "error_base_deg": figure(7.0)},
               "mode": "yaw", "skipped": 0},
  }
  d = root / variant / f"seed{seed}"
  d.mkdir(parents=True)
  (d / "invariance.json").write_text(json.dumps({"summary": summary}))


def write_metrics(root, variant, seed, ap5, ap10):
  d = root / variant / f"seed{seed}" / "eval"
  d.mkdir(parents=True)
  metrics = {"5deg2cm": {"mug": 0.0, "mean": ap5}, "10deg5cm": {"mug": 0.0, "mean": ap10}}
  (d / "metrics.json").write_text(json.dumps({"metrics": metrics}))


def test_rows_are_mean_std_range_of_the_runs_medians(tmp_path, capsys):
  reports, study = tmp_path / "reports", tmp_path / "study"
  for seed, rot in ((1, 100.0), (2, 110.0), (3, 120.0)):
    write_report(reports, "base", seed, rot, 1.5, 5.0)
    write_metrics(study, "base", seed, 10.0 + seed, 30.0)
  write_report(reports, "model.grid=equirectangular", 2, 90.0, 0.25, 4.0, ("equirectangular", 192))
  (reports / "model.grid=super_fibonacci" / "seed1").mkdir(parents=True)  # unfinished: skipped
  assert invariance_table.main([str(reports), "--study", str(study)]) == 0
  lines = capsys.readouterr().out.splitlines()
  base = next(line for line in lines if line.startswith("| base |"))
  # Medians 100, 110, 120: mean 110, sample std 10; the all-pairs fit 2 lower; AP 11, 12, 13.
  assert "| healpix, 192 | 1,2,3 | 110.0 ± 10.0 (100.0–120.0) | 108.0 ± 10.0 (98.0–118.0) |" in base
  assert "| 1.50 ± 0.00 (1.50–1.50) |" in base and "999" not in base
  assert base.endswith("| 12.0 ± 1.0 (11.0–13.0) | 30.0 ± 0.0 (30.0–30.0) |")
  eq = next(line for line in lines if line.startswith("| model.grid=equirectangular |"))
  assert "| equirectangular, 192 | 2 | 90.0 | 88.0 | 0.25 |" in eq and eq.endswith("| - | - |")
  assert not any("super_fibonacci" in line for line in lines)


def test_no_reports_is_an_error_naming_the_folder(tmp_path, capsys):
  assert invariance_table.main([str(tmp_path)]) == 2
  assert str(tmp_path) in capsys.readouterr().err


def test_by_symmetry_is_the_median_of_each_elements_records(tmp_path, capsys):
  names = ["identity", "90 deg about (0, 0, 1)", "180 deg about (1, 0, 0)"]
  for seed, shift in ((1, 0.0), (2, 4.0)):
    d = tmp_path / "base" / f"seed{seed}"
    d.mkdir(parents=True)
    split = {"rotation_deg": [10.0 + shift, 170.0, 30.0 + shift, 20.0 + shift, 160.0],
             "rotation_index": [1, 2, 1, 1, 2]}
    summary = {"grid": {"name": "healpix", "cells": 192, "symmetries": names}}
    (d / "invariance.json").write_text(json.dumps({"summary": summary,
                                                   "split": {"symmetries": split}}))
  assert invariance_table.main([str(tmp_path), "--by_symmetry"]) == 0
  lines = capsys.readouterr().out.splitlines()
  # Element 1: medians 20 and 24 (mean 22, std 2.83); element 2: 165 on both seeds.
  assert "| base | 90 deg about (0, 0, 1) | 2 | 22.0 ± 2.8 (20.0–24.0) |" in lines
  assert "| base | 180 deg about (1, 0, 0) | 2 | 165.0 ± 0.0 (165.0–165.0) |" in lines
  assert not any("identity" in line for line in lines)
