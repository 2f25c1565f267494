"""The measured half of docs/ablations.md: the paper's ablation tables beside a study's runs.

  python scripts/ablation_report.py studies/ablations            # prints the markdown
  python scripts/ablation_report.py studies/ablations --split hard
  python scripts/ablation_report.py STUDY --tables grid,loss   # some of the five tables

Reads `<study>/table.json` (written by `python -m sphere_jax.cli.study`, itself computed from the
runs' own metrics.json and eval/nocs_errors.md), never a number typed in by hand, except the
paper's columns below (the SpherePose paper's ablation tables, REAL275). For every row it prints
mean ± sample std over seeds and the min–max range, and a verdict per metric against the row
the paper compares it with:

* holds: the measured difference has the paper's sign and the two seed ranges do not overlap;
* within spread: the ranges overlap (more seeds or a longer budget could tell);
* reversed: the opposite sign, ranges apart;
* not run yet: a row without evaluated seeds.

Beside it, a paired verdict: seed k of every row trains on the same batches in the same order
(every draw of the data pipeline follows from the seed) and, where a row's parameters have the
base's shapes (the loss rows), from the same initial weights; so the per-seed difference row
minus reference cancels what the seed does to both. It prints the mean of those differences
over the seeds both rows ran and how many of them have the paper's sign:

* holds (k/k): every seed's difference has the paper's sign;
* reversed (k/k): every one the opposite sign;
* mixed (j/k): some each way (a zero difference counts as neither).

With 2-3 seeds this is a count, not a significance test: for a row no different from its
reference, every seed with the paper's sign happens by chance 1 time in 8 with 3 seeds, 1 in 4
with 2.

The paper's rows are compared with the study's base row (the CPU default), which in the
backbone and encoder tables is not the paper's full model: there the paper's own row of the
base's setting (no backbone; L = 2) is the reference of the paper's difference.
"""

import argparse
import json
import os
import sys

METRICS = ("5deg2cm", "10deg5cm")  # the paper's columns with a measured twin
PAPER_COLUMNS = ("5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")
FULL = (58.2, 67.4, 76.2, 88.2)  # the paper's full model (every table's best-setting row)

# key: (title, [(label, study variant or None, paper values)], index of the base's row)
TABLES = {
  "loss": (
    "Correspondence loss (the paper's loss ablation table)",
    [
      ("L1", "loss.name=l1", (56.0, 64.6, 74.4, 86.1)),
      ("Smooth L1", "loss.name=smooth_l1", (54.6, 63.2, 72.6, 83.3)),
      ("Hyperbolic L1", "loss.name=hyperbolic_l1", (58.0, 66.5, 73.5, 85.0)),
      ("L2", "loss.name=l2", (54.2, 62.6, 72.2, 83.2)),
      ("Hyperbolic L2 (base)", "base", FULL),
    ],
    4,
  ),
  "grid": (
    "Spherical grid (the paper's grid ablation table)",
    [
      ("HEALPix (base)", "base", FULL),
      ("Equirectangular", "model.grid=equirectangular", (55.7, 64.7, 72.1, 83.6)),
      ("Super-Fibonacci spirals", "model.grid=super_fibonacci", (56.5, 65.0, 75.8, 87.2)),
    ],
    0,
  ),
  "backbone": (
    "Point cloud backbone (the paper's backbone and point-feature ablation tables)",
    [
      ("None (base)", "base", (55.9, 64.6, 74.3, 86.7)),
      ("PointNet++ (xyz)", "model.point_backbone=pointnet2", (56.3, 64.7, 73.2, 84.4)),
      ("ColorPointNet++", "model.point_backbone=colorpointnet2", FULL),
    ],
    0,
  ),
  "features": (
    "Point-wise features: RGB and radius (the paper's point-feature ablation table)",
    [
      ("RGB and radius (base)", "base", FULL),
      ("without RGB", "model.use_rgb=false", (56.8, 65.9, 75.9, 87.7)),
      ("without radius", "model.use_radius=false", (52.3, 58.9, 72.3, 83.6)),
    ],
    0,
  ),
  "layers": (
    "Encoder layers (the paper's encoder ablation table)",
    [
      ("0", "model.num_layers=0", (20.7, 23.9, 56.2, 65.8)),
      ("2 (base)", "base", (53.6, 61.3, 74.0, 85.8)),
      ("4", "model.num_layers=4", (55.7, 64.5, 75.2, 86.5)),
      ("6", None, FULL),
      ("8", None, (57.9, 66.7, 74.9, 86.2)),
    ],
    1,
  ),
}

# Orderings between two variants that the paper's text names (neither of them the base).
PAIRS = (
  ("Hyperbolic L1 > L1", "loss.name=hyperbolic_l1", "loss.name=l1", (58.0, 56.0)),
  ("L1 > Smooth L1", "loss.name=l1", "loss.name=smooth_l1", (56.0, 54.6)),
  (
    "Super-Fibonacci > equirectangular",
    "model.grid=super_fibonacci",
    "model.grid=equirectangular",
    (56.5, 55.7),
  ),
)


def class_mean(rows: dict, variant: str, metric: str) -> dict:
  """A row's class-mean cell of `metric` as the study writes it ({} when absent)."""
  return rows.get(variant, {}).get("metrics", {}).get(metric, {}).get("mean") or {}


def stat(rows: dict, variant: str, metric: str) -> dict | None:
  cell = class_mean(rows, variant, metric)
  return cell if cell.get("n") else None


def cell_text(s: dict | None, fmt: str = ".1f") -> str:
  if s is None:
    return "not run yet"
  spread = f" ± {s['std']:{fmt}}" if s["n"] > 1 else ""
  return f"{s['mean']:{fmt}}{spread} ({s['min']:{fmt}}–{s['max']:{fmt}})"


def verdict(row: dict | None, ref: dict | None, paper_delta: float) -> str:
  """The rule of the module docstring (higher is better); paper_delta: the paper's row minus
  the paper's reference row."""
  if row is None or ref is None:
    return "not run yet"
  if paper_delta == 0:
    return "paper: equal"
  if row["min"] <= ref["max"] and ref["min"] <= row["max"]:
    return "within spread"
  return "holds" if (row["mean"] > ref["mean"]) == (paper_delta > 0) else "reversed"


def seed_values(rows: dict, variant: str, metric: str) -> dict[str, float]:
  """{seed: class-mean value} of a row's evaluated seeds."""
  return class_mean(rows, variant, metric).get("values", {})


def paired_verdict(row: dict[str, float], ref: dict[str, float], paper_delta: float) -> str:
  """The paired rule of the module docstring over the seeds both rows ran."""
  seeds = sorted(set(row) & set(ref), key=int)
  if not seeds:
    return "not run yet"
  diffs = [row[k] - ref[k] for k in seeds]
  mean = sum(diffs) / len(diffs)
  if paper_delta == 0:
    return f"{mean:+.1f}, paper: equal"
  agree = sum(1 for d in diffs if d * paper_delta > 0)
  oppose = sum(1 for d in diffs if d * paper_delta < 0)
  n = len(diffs)
  word = "holds" if agree == n else "reversed" if oppose == n else "mixed"
  return f"{mean:+.1f}, {word} ({oppose if word == 'reversed' else agree}/{n})"


def md_row(cells: list[str]) -> str:
  return "| " + " | ".join(cells) + " |"


def row_cells(rows: dict, label: str, variant: str, paper: tuple, base_paper: tuple) -> list[str]:
  """One measured row: seeds, paper and measured values, the unpaired and paired verdicts."""
  s5, s10 = (stat(rows, variant, m) for m in METRICS)
  seeds = rows.get(variant, {}).get("evaluated_seeds", [])
  cells = [label, str(len(seeds)), f"{paper[0]:.1f}", cell_text(s5), f"{paper[3]:.1f}"]
  cells += [cell_text(s10), cell_text(stat(rows, variant, "IoU75"))]
  cells.append(cell_text(stat(rows, variant, "nocs_angle_deg"), ".2f"))
  if variant == "base":
    return cells + ["(the reference)", ""]
  verdicts, paired = [], []
  for m in METRICS:
    j = PAPER_COLUMNS.index(m)
    d = paper[j] - base_paper[j]
    verdicts.append(f"{verdict(stat(rows, variant, m), stat(rows, 'base', m), d)} ({d:+.1f})")
    paired.append(paired_verdict(seed_values(rows, variant, m), seed_values(rows, "base", m), d))
  return cells + ["; ".join(verdicts), "; ".join(paired)]


HEAD = [
  "row", "seeds", "paper 5deg2cm", "measured 5deg2cm", "paper 10deg5cm", "measured 10deg5cm",
  "measured IoU75", "NOCS angle (deg)", "verdict (5deg2cm; 10deg5cm)",
  "paired difference, verdict (5deg2cm; 10deg5cm)",
]  # fmt: skip


def render(table: dict, split: str, keys: tuple[str, ...] = tuple(TABLES)) -> str:
  """The markdown of the tables named by `keys` and of the orderings among their rows."""
  rows = table["splits"][split]
  out = []
  shown = set()
  for title, entries, base_index in (TABLES[k] for k in keys):
    shown |= {variant for _, variant, _ in entries}
    base_paper = entries[base_index][2]
    out += [f"### {title}", "", md_row(HEAD), "|---|" + ":-:|" * (len(HEAD) - 1)]
    for label, variant, paper in entries:
      if variant is None:
        cells = [label, "-", f"{paper[0]:.1f}", "not in this study", f"{paper[3]:.1f}"]
        out.append(md_row(cells + [""] * 5))
      else:
        out.append(md_row(row_cells(rows, label, variant, paper, base_paper)))
    out.append("")
  pairs = [p for p in PAIRS if {p[1], p[2]} <= shown]
  if pairs:
    out += ["### Orderings between two variants", ""]
    out += [
      md_row(
        ["ordering (paper 5deg2cm)", "measured 5deg2cm", "verdict", "paired difference, verdict"]
      )
    ]
    out += ["|---|---|---|---|"]
  for label, a, b, (pa, pb) in pairs:
    sa, sb = stat(rows, a, "5deg2cm"), stat(rows, b, "5deg2cm")
    got = "not run yet" if sa is None or sb is None else f"{sa['mean']:.1f} vs {sb['mean']:.1f}"
    paired = paired_verdict(
      seed_values(rows, a, "5deg2cm"), seed_values(rows, b, "5deg2cm"), pa - pb
    )
    out.append(md_row([f"{label} ({pa} vs {pb})", got, verdict(sa, sb, pa - pb), paired]))
  return "\n".join(out) + ("\n" if pairs else "")


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("study", help="the study folder (holds table.json)")
  parser.add_argument("--split", default="test", help="evaluation split of the table (test)")
  parser.add_argument(
    "--tables",
    default=",".join(TABLES),
    help=f"comma-separated tables to print, of {','.join(TABLES)} (all)",
  )
  args = parser.parse_args(argv)
  keys = tuple(k for k in args.tables.split(",") if k)
  unknown = [k for k in keys if k not in TABLES]
  if unknown or not keys:
    print(
      f"error: --tables: unknown {unknown or 'empty'}; choose from {list(TABLES)}", file=sys.stderr
    )
    return 2
  path = os.path.join(args.study, "table.json")
  try:
    with open(path) as f:
      table = json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    print(f"error: {path}: {e}", file=sys.stderr)
    return 2
  if args.split not in table.get("splits", {}):
    print(f"error: {path}: no split {args.split!r} (has {list(table.get('splits', {}))})")
    return 2
  print(render(table, args.split, keys), end="")
  return 0


if __name__ == "__main__":
  sys.exit(main())
