"""Folders of standard NOCS result pickles: reading them and scoring them with a benchmark's rules.

The files are the per-image pickles NOCS, VI-Net and AG-Pose write (and `runner.write_results`
writes): a dict with `result_dicts.REQUIRED_KEYS`, or a list of such dicts. This module adds what
comes from files: safe unpickling (`safe_pickle`: plain data only, never code from the file), the
path for messages, VI-Net's default handle visibility, and the checks that only a file can fail
(`result_dicts.check_result_fields`); `nocs_metrics.compute_metrics` then checks each dict's
contents (`result_dicts.validate_result`), as it does for in-memory results.
"""

import glob
import os
import warnings
from typing import Any

import numpy as np

from sphere_jax.eval import ground_truth, nocs_metrics, result_dicts
from sphere_jax.io import safe_pickle


def load_results(
  folder: str, gt_root: str | None = None, dataset: str = "nocs"
) -> list[dict[str, Any]]:
  """Reads every *.pkl under `folder` (recursively, sorted by path) as result dicts.

  A pickle may hold one dict or a list of dicts. Each dict gets "result_path" (for messages);
  a missing gt_handle_visibility is filled with ones, as VI-Net's `evaluate` does. `gt_root`:
  each result's ground truth is replaced by its image's under that dataset root
  (`ground_truth.attach`: the label files or the official gts pickles), for pickles of
  predict.py or of another method that carry none.
  """
  paths = sorted(glob.glob(os.path.join(folder, "**", "*.pkl"), recursive=True))
  if not paths:
    raise FileNotFoundError(f"no *.pkl result files under {folder!r}")
  results, filled = [], 0
  for path in paths:
    loaded = safe_pickle.read(path, what="result file")  # latin1 retry for Python 2 pickles
    items = loaded if isinstance(loaded, list) else [loaded]
    for i, item in enumerate(items):
      source = path if isinstance(loaded, dict) else f"{path}[{i}]"
      if not isinstance(item, dict):
        raise ValueError(f"{source}: holds {type(item).__name__}, want a result dict")
      if gt_root is not None:
        try:
          item = ground_truth.attach(item, gt_root, dataset)
        except ValueError as e:
          raise ValueError(f"{source}: --gt: {e}") from None
      missing = [k for k in result_dicts.REQUIRED_KEYS if k not in item]
      if missing:
        raise ValueError(f"{source}: result lacks keys {missing}")
      result_dicts.check_result_fields(item, source)
      if "gt_handle_visibility" not in item:
        item["gt_handle_visibility"] = np.ones(len(item["gt_class_ids"]), dtype=np.int64)
        filled += 1
      item.setdefault("result_path", source)
      results.append(item)
  if filled:
    warnings.warn(
      f"{filled} results under {folder} lack gt_handle_visibility; assumed 1", stacklevel=2
    )
  return results


def evaluate_folder(
  folder: str, dataset: str = "nocs", gt_root: str | None = None, **kwargs: Any
) -> nocs_metrics.NocsMetrics:
  """load_results + compute_metrics with the class list and symmetry rules of `dataset`.

  dataset: "nocs" (CAMERA25 / REAL275) or "housecat6d"; gt_root: see load_results; kwargs go
  to compute_metrics.
  """
  if dataset not in nocs_metrics.PROTOCOLS:
    raise ValueError(f"dataset {dataset!r} not in {sorted(nocs_metrics.PROTOCOLS)}")
  protocol = nocs_metrics.PROTOCOLS[dataset]
  kwargs.setdefault("handle_mug", protocol.handle_mug)
  results = load_results(folder, gt_root, dataset)
  return nocs_metrics.compute_metrics(
    results, protocol.class_names, protocol.symmetric_names, **kwargs
  )
