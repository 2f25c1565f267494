"""Tests of the benchmark's old-beside-new machinery (benchmarks/old_new.py); no timing runs."""

import itertools

import pytest
from flax import nnx

from benchmarks import old_new
from sphere_jax import config as config_lib
from sphere_jax.models import dinov2


def test_variants_set_exactly_the_speed_switches():
  base = config_lib.load_config_file("configs/real275.py")
  assert not base.model.scan_layers and base.model.tsnet.grouping == "dense"  # the defaults
  old = old_new.variant_config(base, "old")
  # 'old' is the paper config with ball query in ColorPointNet++ too (the paper's: kNN).
  assert base.model.pointnet2.grouping == "knn_dense" and old.model.pointnet2.grouping == "dense"
  old.model.pointnet2.grouping = "knn_dense"
  assert old.to_dict() == base.to_dict()
  for name in ("knn", "knn_dense"):
    v = old_new.variant_config(base, name)
    assert v.model.pointnet2.grouping == v.model.tsnet.grouping == name
    assert not v.model.scan_layers
  seg = old_new.variant_config(base, "segment")
  assert not seg.model.scan_layers
  assert seg.model.pointnet2.grouping == seg.model.tsnet.grouping == "segment"
  scan = old_new.variant_config(base, "scan")
  assert scan.model.scan_layers
  assert scan.model.pointnet2.grouping == scan.model.tsnet.grouping == "dense"
  # Nothing else changes, and the input is left alone (copies).
  changed = {"scan_layers", "pointnet2", "tsnet"}
  for name in ("scan", "segment", "knn", "knn_dense"):
    v = old_new.variant_config(base, name)
    assert {k for k in base.model if v.model[k] != base.model[k]} <= changed
    assert {k for k in base if k != "model" and v[k] != base[k]} == set()
  assert not base.model.scan_layers
  with pytest.raises(ValueError, match="unknown variant 'fast'"):
    old_new.variant_config(base, "fast")


def test_old_variant_unrolls_dinov2():
  model = nnx.eval_shape(
    lambda: dinov2.DinoV2(embed_dim=32, depth=2, num_heads=2, rngs=nnx.Rngs(0))
  )
  model.scan = True
  old_new.apply_variant_to_model(model, "old")
  assert not model.scan
  old_new.apply_variant_to_model(model, "scan")
  assert model.scan
  old_new.apply_variant_to_model(model, "segment")
  assert not model.scan


def test_interleaved_times_in_turns_and_takes_medians(monkeypatch):
  calls = []
  clock = itertools.count()
  monkeypatch.setattr(old_new.time, "perf_counter", lambda: float(next(clock)))
  fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
  times = old_new.interleaved(fns, rounds=3, warmup=1)
  assert calls == ["a", "b"] * 4  # warm-up round, then a, b, a, b, ...
  assert times == {"a": 1.0, "b": 1.0}  # each call spans one clock tick


def test_comparison_table_gives_ratios_to_old():
  figures = (("step (s)", "step_s", ".2f", False), ("absent", "nope", ".1f", False))
  table = old_new.comparison_table(
    "train", {"old": {"step_s": 2.0}, "new": {"step_s": 1.0}, "segment": {"step_s": 3.0}}, figures
  )
  lines = table.splitlines()
  assert lines[0] == "| train | old | new | segment | new / old | segment / old |"
  assert lines[2] == "| step (s) | 2.00 | 1.00 | 3.00 | 0.50x | 1.50x |"
  assert len(lines) == 3  # a figure no variant has is left out


def test_compiles_alternate_their_order_and_report_the_median():
  order, clock = [], itertools.count(1)

  def fn(name):
    def compile_once():
      order.append(name)
      return {"compile_s": float(next(clock)), "other": name}

    return compile_once

  figs = old_new.compiled_in_turns({"a": fn("a"), "b": fn("b")}, repeats=3)
  assert order == ["a", "b", "b", "a", "a", "b"]  # a later compile is not always the same one
  assert figs["a"]["compile_s_all"] == [1.0, 4.0, 5.0] and figs["a"]["compile_s"] == 4.0
  assert figs["b"]["compile_s_all"] == [2.0, 3.0, 6.0] and figs["b"]["other"] == "b"


def test_baseline_table_gives_now_over_then_and_corrects_for_the_peak():
  then = {"old": {"step_s": 0.4, "steps_per_s": 2.5, "compile_s": 30.0}}
  now = {"old": {"step_s": 0.2, "steps_per_s": 5.0, "compile_s": 33.0}, "scan": {"step_s": 1.0}}
  # The second run's machine was twice as fast at a matmul: half of the 2x is the machine.
  text = old_new.baseline_table("train", now, then, old_new.TRAIN_FIGURES, peaks=(200.0, 100.0))
  rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines()[2:]}
  assert rows["old: step (s)"].endswith("| 0.400 | 0.200 | 0.50x | 1.00x |")
  assert rows["old: steps/s"].endswith("| 2.50 | 5.00 | 2.00x | 1.00x |")
  assert rows["old: compile (s)"].endswith("| 30.0 | 33.0 | 1.10x |  |")  # not a timed rate
  assert not any(k.startswith("scan") for k in rows)  # only variants both runs have
  no_peak = old_new.baseline_table("train", now, then, old_new.TRAIN_FIGURES)
  assert "| 0.400 | 0.200 | 0.50x |  |" in no_peak
