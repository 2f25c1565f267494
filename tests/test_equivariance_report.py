"""sphere_jax.eval.equivariance_report: per-category statistics and the files it writes."""

import json

import numpy as np

from sphere_jax.eval import equivariance, equivariance_report

NAMES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]


def test_summarise_per_category_and_write(tmp_path):
  records = {
    "instance": [0, 1, 2, 0],
    "rotation_index": [1, 1, 1, 2],
    "rotation_deg": [1.0, 2.0, 10.0, 3.0],
    "anchor:cells": [0.0, 0.5, np.inf, 0.1],
  }
  instances = [
    equivariance.Instance("a", 0, True),
    equivariance.Instance("a", 0, True),
    equivariance.Instance("b", 2, False),
  ]
  split = {
    "haar": records,
    "symmetries": {},
    "grid": {"name": "healpix", "cells": 48},
    "instance_category": [0, 0, 2],
  }
  render = {
    "mode": "yaw",
    "skipped": 1,
    "records": {
      "instance": [0],
      "category": [5],
      "symmetric": [False],
      "turn_deg": [30.0],
      "equivariance_deg": [4.0],
      "error_base_deg": [9.0],
      "error_turned_deg": [8.0],
    },
  }
  summary = equivariance_report.summarise(split, instances, render, NAMES)
  bottle = summary["haar"]["bottle"]["rotation_deg"]
  assert bottle == {"count": 3, "median": 2.0, "mean": 2.0, "p90": 2.8, "max": 3.0}
  assert summary["haar"]["camera"]["rotation_deg"]["count"] == 1
  assert summary["haar"]["all"]["anchor:cells"]["count"] == 3  # inf left out
  assert "symmetries" not in summary and summary["render"]["mug"]["equivariance_deg"]["max"] == 4
  result = {"class_names": NAMES, "split": split, "render": render, "summary": summary}
  paths = equivariance_report.write(str(tmp_path / "out"), result)
  assert [p.rsplit("/", 1)[1] for p in paths] == ["invariance.json", "invariance.png"]
  assert json.loads(open(paths[0]).read())["summary"]["render"]["skipped"] == 1
  assert open(paths[1], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
