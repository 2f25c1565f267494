"""A study's table, computed only from what its runs wrote to disk.

Per run and test split: `<split folder>/metrics.json` (class APs in percent, `evaluate.py`),
the mean NOCS angle error from `<split folder>/nocs_errors.md` (the row not named "(paper)";
evaluate.py writes it when the test set uses ground-truth masks) and the wall time recorded in
`study_run.json`. Per variant: mean, std over seeds (ddof = 1, the unbiased sample variance;
absent for a single seed), min and max, and the number of seeds that have the value.
"""

import os
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sphere_jax.config import NOCS_CATEGORIES
from sphere_jax.io import atomic_write
from sphere_jax.study import execute
from sphere_jax.study.plan import RunSpec

AP_METRICS = ("5deg2cm", "10deg5cm", "IoU75")
# Also kept in table.json, not tabled.
EXTRA_AP_METRICS = ("IoU25", "IoU50", "5deg5cm", "10deg2cm")
NOCS_ANGLE = "nocs_angle_deg"
WALL = "wall_min"
HEADERS = {NOCS_ANGLE: "NOCS angle err. (deg)", WALL: "wall (min)"}
# study.png's y axes: the APs are class means in percent.
Y_LABELS = {NOCS_ANGLE: "mean NOCS angle error (degrees)", WALL: "wall time (minutes)"}
AP_Y_LABEL = "class-mean AP (%)"
# study.png's legend: the bars, the seeds' dots, and the marks of runs without metrics.
BAR_LABEL = "variant mean ± std over seeds"
SEED_LABEL = "one seed"
FAILED_LABEL = "failed run (no metrics)"
PENDING_LABEL = "run without metrics yet"
LEGEND_ORDER = (BAR_LABEL, SEED_LABEL, FAILED_LABEL, PENDING_LABEL)
# What a rotation-only run (`train.ts_from`) records of its frozen t/s network
# (sphere_jax/train/shared_ts.py RECORD; not imported: the table needs no JAX).
TS_RECORD = "ts_from.json"


def nocs_angle(split_dir: str) -> float | None:
  """Mean NOCS angle error of the run: its own row of nocs_errors.md, None if absent."""
  path = os.path.join(split_dir, "nocs_errors.md")
  if not os.path.exists(path):
    return None
  with open(path) as f:
    rows = [line for line in f if line.startswith("|")][2:]  # below the header and rule
  ours = [r for r in rows if "(paper)" not in r]  # the published rows are named "... (paper)"
  if not ours:
    raise ValueError(f"{path}: no row of the run itself")
  cells = [c.strip() for c in ours[0].strip().strip("|").split("|")]
  try:
    return float(cells[1])
  except (IndexError, ValueError) as e:
    raise ValueError(f"{path}: cannot read the angle of row {ours[0].strip()!r}") from e


def run_values(workdir: str, split: execute.EvalSplit) -> dict | None:
  """{metric: {category or "mean": value}} of one run on one split; None if not evaluated."""
  metrics = execute.read_json_or_none(execute.metrics_path(workdir, split))
  if metrics is None:
    return None
  if "metrics" not in metrics:
    raise ValueError(f"{execute.metrics_path(workdir, split)}: no 'metrics' section")
  out = {}
  for name in AP_METRICS + EXTRA_AP_METRICS:
    per_class = metrics["metrics"].get(name, {})
    out[name] = {c: per_class.get(c) for c in (*NOCS_CATEGORIES, "mean")}
  out[NOCS_ANGLE] = {"mean": nocs_angle(os.path.join(workdir, split.folder))}
  seconds, interrupted = execute.wall_seconds(workdir)
  out[WALL] = {"mean": None if seconds is None else seconds / 60.0}
  out["interrupted_attempts"] = interrupted
  return out


def failed(workdir: str) -> bool:
  """The study's last attempt of this run (`study_run.json`) finished with a non-zero status."""
  record = execute.read_json_or_none(os.path.join(workdir, execute.RUN_RECORD)) or {}
  attempts = record.get("attempts", [])
  return bool(attempts) and attempts[-1].get("rc") not in (None, 0)


def summarise(values: Sequence[float | None]) -> dict:
  """n, mean, std (ddof 1), min, max over the values that are present and finite."""
  x = np.array([v for v in values if v is not None and np.isfinite(v)], np.float64)
  if x.size == 0:
    return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
  return {
    "n": int(x.size),
    "mean": float(x.mean()),
    "std": float(x.std(ddof=1)) if x.size > 1 else None,
    "min": float(x.min()),
    "max": float(x.max()),
  }


def aggregate(out: str, runs: Sequence[RunSpec], splits: Sequence[execute.EvalSplit]) -> dict:
  """table.json's contents: per split, per variant (plan order), per metric and category."""
  variants: dict[str, list[RunSpec]] = {}
  for run in runs:
    variants.setdefault(run.variant, []).append(run)
  table = {"study": os.path.abspath(out), "std": "sample std over seeds, ddof=1", "splits": {}}
  for split in splits:
    rows = {}
    for variant, members in variants.items():
      per_seed = {r.seed: run_values(os.path.join(out, r.name), split) for r in members}
      done = {s: v for s, v in per_seed.items() if v is not None}
      metrics = {}
      for name in (*AP_METRICS, *EXTRA_AP_METRICS, NOCS_ANGLE, WALL):
        keys = done[next(iter(done))][name].keys() if done else ["mean"]
        metrics[name] = {
          k: {
            **summarise([v[name][k] for v in done.values()]),
            "values": {str(s): v[name][k] for s, v in done.items()},
          }  # fmt: skip
          for k in keys
        }
      rows[variant] = {
        "overrides": [list(o) for o in members[0].overrides],
        "seeds": sorted(per_seed),
        "evaluated_seeds": sorted(done),
        # Not evaluated because the study's last attempt of the run (train or evaluate) failed;
        # the other missing seeds are still to run (or were interrupted).
        "failed_seeds": sorted(
          r.seed for r in members if r.seed not in done and failed(os.path.join(out, r.name))
        ),
        "interrupted_attempts": sum(v["interrupted_attempts"] for v in done.values()),
        "metrics": metrics,
      }
    table["splits"][split.name] = rows
  return table


def _cell(stats: dict, digits: int = 1) -> str:
  if not stats or stats["n"] == 0:
    return "-"
  text = f"{stats['mean']:.{digits}f}"
  if stats["std"] is not None:
    text += f" ± {stats['std']:.{digits}f} ({stats['min']:.{digits}f}–{stats['max']:.{digits}f})"
  return text


def _seeds_cell(row: dict) -> str:
  """'2/3' evaluated of the variant's seeds, '1/3 (2 failed)' when runs failed."""
  text = f"{len(row['evaluated_seeds'])}/{len(row['seeds'])}"
  failures = len(row.get("failed_seeds", []))
  return text + (f" ({failures} failed)" if failures else "")


def _markdown(header: list[str], rows: list[list[str]]) -> list[str]:
  lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
  return lines + ["| " + " | ".join(r) + " |" for r in rows]


def markdown(table: dict, plan: dict) -> str:
  """table.md: headline per split, then per-category tables of the AP metrics."""
  seeds = sorted({r["seed"] for r in plan["runs"]})
  lines = [
    f"# Study {table['study']}",
    "",
    f"Base config `{plan['base']}`; fixed overrides: "
    + (", ".join(f"`{k}={v}`" for k, v in plan["sets"]) or "none")
    + f"; seeds {seeds}.",
    "Cells: mean ± std over seeds (sample std, ddof 1) (min–max); APs are class means in %.",
    "Wall time: train.py + evaluate.py subprocesses of the run, finished attempts only.",
    *_ts_lines(table.get("ts_networks") or {}, len(plan["runs"])),
  ]
  for split, rows in table["splits"].items():
    cols = [*AP_METRICS, NOCS_ANGLE, WALL]
    body = [
      [f"`{v}`", _seeds_cell(r)]
      + [_cell(r["metrics"][c]["mean"], 2 if c == NOCS_ANGLE else 1) for c in cols]
      for v, r in rows.items()
    ]
    lines += ["", f"## {split}: class mean", ""]
    lines += _markdown(["variant", "seeds"] + [HEADERS.get(c, c) for c in cols], body)
    for metric in AP_METRICS:
      body = [
        [f"`{v}`"] + [_cell(r["metrics"][metric].get(c, {})) for c in NOCS_CATEGORIES]
        for v, r in rows.items()
      ]
      lines += ["", f"### {split}: {metric} per category", ""]
      lines += _markdown(["variant", *NOCS_CATEGORIES], body)
    interrupted = {v: n for v, r in rows.items() if (n := r["interrupted_attempts"])}
    if interrupted:
      lines += ["", f"Interrupted attempts (wall time is a lower bound): {interrupted}"]
  return "\n".join(lines) + "\n"


def ts_networks(out: str, runs: Sequence[RunSpec]) -> dict:
  """{run name: its TS_RECORD} of the runs trained rotation-only (`train.ts_from`)."""
  records = {r.name: execute.read_json_or_none(os.path.join(out, r.name, TS_RECORD)) for r in runs}
  return {name: record for name, record in records.items() if record is not None}


def _ts_lines(records: dict, total: int) -> list[str]:
  """One line per frozen t/s network the runs trained on (its runs named if there are several)."""
  groups = {}
  for name, r in records.items():
    groups.setdefault((r["ts_from"], r["step"], r["sha256"]), []).append(name)
  lines = []
  for (source, step, digest), names in groups.items():
    which = f"runs {', '.join(names)}" if len(groups) > 1 else f"{len(names)} of {total} runs"
    lines.append(
      f"Rotation-only: {which} on the frozen t/s network of `{source}` step {step} "
      f"(sha256 {digest[:12]})."
    )
  return lines


def plot(table: dict, path: str) -> str:
  """Writes `figure(table)` to `path` (study.png); returns `path`."""
  figure(table).savefig(path, dpi=90)
  return path


def figure(table: dict) -> Figure:
  """Bar chart per metric (rows: splits): bars = variant means, error bars = std, dots = seeds.

  A variant's failed runs (`failed_seeds`) are red crosses and its runs without metrics yet
  (not evaluated, or interrupted) grey circles, each at the foot of its column, so a missing or
  low bar is never read as a measured one; the figure's legend names every mark.
  """
  cols = [*AP_METRICS, NOCS_ANGLE, WALL]
  splits = list(table["splits"].items())
  fig = Figure(figsize=(3.2 * len(cols), 3.2 * len(splits) + 1.2))
  FigureCanvasAgg(fig)
  axes = fig.subplots(len(splits), len(cols), squeeze=False)
  for row, (split, rows) in enumerate(splits):
    names = list(rows)
    x = np.arange(len(names))
    for ax, metric in zip(axes[row], cols):
      stats = [rows[v]["metrics"][metric]["mean"] for v in names]
      means = [np.nan if s["mean"] is None else s["mean"] for s in stats]
      errs = [0.0 if s["std"] is None else s["std"] for s in stats]
      ax.bar(x, means, yerr=errs, capsize=3, color="tab:blue", alpha=0.7, label=BAR_LABEL)
      for i, s in enumerate(stats):
        seeds = [v for v in s["values"].values() if v is not None]
        ax.plot([i] * len(seeds), seeds, "k.", markersize=4, label=SEED_LABEL)
      _mark_missing(ax, [rows[v] for v in names])
      ax.set_title(f"{split}: {HEADERS.get(metric, metric)}", fontsize="small")
      ax.set_ylabel(Y_LABELS.get(metric, AP_Y_LABEL), fontsize="small")
      ax.set_xticks(x, names, rotation=60, ha="right", fontsize="x-small")
      ax.set_xlim(-0.6, len(names) - 0.4)
      ax.grid(axis="y", alpha=0.3)
  handles = {}
  for ax in axes.flat:
    for handle, label in zip(*ax.get_legend_handles_labels()):
      handles.setdefault(label, handle)
  shown = [label for label in LEGEND_ORDER if label in handles]  # the marks this figure has
  fig.legend([handles[label] for label in shown], shown, loc="upper center", ncol=len(shown),
             fontsize="small", frameon=False)  # fmt: skip
  fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / fig.get_figheight()))
  return fig


def _mark_missing(ax, variants: list[dict]) -> None:
  """At the foot of each variant's column (axes coordinates, whatever the y range): a red cross
  per failed seed, a grey circle per seed not evaluated yet, side by side."""
  foot = ax.get_xaxis_transform()  # x in data units, y in axes units
  for i, r in enumerate(variants):
    missing = [s for s in r["seeds"] if s not in r["evaluated_seeds"]]
    for k, seed in enumerate(missing):
      dx = (k - (len(missing) - 1) / 2) * 0.18
      bad = seed in r.get("failed_seeds", [])
      ax.plot([i + dx], [0.04], "x" if bad else "o", transform=foot, clip_on=False,
              color="tab:red" if bad else "0.5", markersize=7 if bad else 5,
              markerfacecolor="none" if not bad else None, markeredgewidth=2 if bad else 1,
              label=FAILED_LABEL if bad else PENDING_LABEL)  # fmt: skip


def write_tables(out: str, plan: dict, splits: Sequence[execute.EvalSplit]) -> dict:
  """Writes <out>/table.json, table.md and study.png; returns the table."""
  from sphere_jax.study.plan import runs_of

  table = aggregate(out, runs_of(plan), splits)
  table["ts_networks"] = ts_networks(out, runs_of(plan))
  atomic_write.write_json(os.path.join(out, "table.json"), table, allow_nan=False)
  with open(os.path.join(out, "table.md"), "w") as f:
    f.write(markdown(table, plan))
  plot(table, os.path.join(out, "study.png"))
  return table
