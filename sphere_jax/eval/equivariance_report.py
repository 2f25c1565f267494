"""The equivariance measurements' summary, JSON and plot (`python -m sphere_jax.cli.invariance`).

`summarise` turns the per-(instance, rotation) records of `equivariance.measure` and
`equivariance_render.measure_renders` into figures per set and per category: count, median,
mean, 90th percentile and max of every figure. `write` puts the records and the summary in
`invariance.json` and draws `invariance.png`: histograms of the rotation error per category
(Haar rotations, grid symmetries, renders) and of the anchor and point-feature errors.
"""

import json
import os

import numpy as np

from sphere_jax.io import atomic_write

JSON_NAME = "invariance.json"
PLOT_NAME = "invariance.png"


def _stats(values) -> dict:
  v = np.asarray(values, np.float64)
  v = v[np.isfinite(v)]
  if not v.size:
    return {"count": 0}
  return {
    "count": int(v.size),
    "median": float(np.median(v)),
    "mean": float(np.mean(v)),
    "p90": float(np.percentile(v, 90)),
    "max": float(np.max(v)),
  }


def _figure_keys(records: dict) -> list[str]:
  skip = {"instance", "rotation_index", "category", "symmetric"}
  return [k for k in records if k not in skip]


def summarise_set(records: dict, categories: np.ndarray, class_names) -> dict:
  """{'all': {figure: stats}, '<class>': {...}} for one set of records."""
  cats = np.asarray(categories)
  out = {"all": {k: _stats(records[k]) for k in _figure_keys(records)}}
  for c in np.unique(cats):
    rows = cats == c
    out[class_names[int(c)]] = {
      k: _stats(np.asarray(records[k])[rows]) for k in _figure_keys(records)
    }
  return out


def summarise(split: dict | None, instances, render: dict | None, class_names) -> dict:
  """The summary of both modes (either may be None)."""
  out = {}
  if split is not None:
    by_instance = np.array([i.category for i in instances])
    for name in ("haar", "symmetries"):
      records = split[name]
      if records:
        out[name] = summarise_set(
          records, by_instance[np.asarray(records["instance"])], class_names
        )
    out["grid"] = split["grid"]
  if render is not None and render["records"]["instance"]:
    out["render"] = summarise_set(render["records"], render["records"]["category"], class_names)
    out["render"]["mode"] = render["mode"]
    out["render"]["skipped"] = render["skipped"]
  return out


def write(out_dir: str, result: dict) -> list[str]:
  """invariance.json (the whole `result`) and invariance.png; returns their paths."""
  os.makedirs(out_dir, exist_ok=True)
  path = os.path.join(out_dir, JSON_NAME)
  atomic_write.write_bytes(path, json.dumps(result, indent=1, sort_keys=True).encode())
  return [path, _plot(out_dir, result)]


def _legend(ax) -> None:
  if ax.get_legend_handles_labels()[0]:
    ax.legend(fontsize=6)


def _category_histograms(ax, values, categories, class_names, title, bins):
  values, categories = np.asarray(values, np.float64), np.asarray(categories)
  for c in np.unique(categories):
    v = values[(categories == c) & np.isfinite(values)]
    ax.hist(v, bins=bins, histtype="step", label=class_names[int(c)])
  ax.set_title(title, fontsize=9)
  ax.set_xlabel("degrees", fontsize=8)
  _legend(ax)


def _plot(out_dir: str, result: dict) -> str:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  names = result["class_names"]
  split, render = result.get("split"), result.get("render")
  fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
  axes = axes.ravel()
  bins = np.linspace(0, 180, 37)
  if split is not None:
    cats = np.array(split["instance_category"])
    for ax, name in zip(axes[:2], ("haar", "symmetries")):
      rec = split[name]
      if rec:
        title = f"R(g P) vs g R(P), {name} ({split['grid']['name']}, M = {split['grid']['cells']})"
        _category_histograms(ax, rec["rotation_deg"], cats[rec["instance"]], names, title, bins)
    ax = axes[3]
    for name, style in (("haar", "-"), ("symmetries", "--")):
      rec = split[name]
      for stage in ("cells", "encoded", "nocs"):
        v = np.asarray(rec.get(f"anchor:{stage}", []), np.float64) if rec else np.array([])
        if v.size:
          ax.hist(
            np.clip(v, 0, 2), bins=40, histtype="step", linestyle=style, label=f"{stage}, {name}"
          )
    ax.set_title("anchor features: relative error at the moved cell", fontsize=9)
    _legend(ax)
    ax = axes[4]
    rec = split["haar"]
    for key in [k for k in rec if k.startswith("feature:")] if rec else []:
      v = np.asarray(rec[key], np.float64)
      ax.hist(np.log10(np.maximum(v, 1e-12)), bins=40, histtype="step", label=key[8:])
    ax.set_title("point features (Haar g): log10 relative error (-12: exactly 0)", fontsize=9)
    _legend(ax)
  if render is not None and render["records"]["instance"]:
    rec = render["records"]
    title = f"renders ({render['mode']}): R(g R) vs g R(R)"
    _category_histograms(axes[2], rec["equivariance_deg"], rec["category"], names, title, bins)
    ax = axes[5]
    ax.hist(rec["error_base_deg"], bins=bins, histtype="step", label="R(R) vs R")
    ax.hist(rec["error_turned_deg"], bins=bins, histtype="step", label="R(g R) vs g R")
    ax.set_title("renders: error against the ground truth", fontsize=9)
    _legend(ax)
  for ax in axes:
    if not ax.has_data():
      ax.set_axis_off()
  fig.suptitle(result.get("title", "equivariance"), fontsize=10)
  fig.tight_layout()
  path = os.path.join(out_dir, PLOT_NAME)
  tmp = path + ".tmp.png"
  fig.savefig(tmp, dpi=90)
  plt.close(fig)
  os.replace(tmp, path)
  return path
