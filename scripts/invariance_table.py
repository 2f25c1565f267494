"""The trained grid rows of docs/invariance.md: equivariance figures over a study's seeds.

  python scripts/invariance_table.py reports/invariance/studies/ablations
  python scripts/invariance_table.py REPORTS --study studies/ablations   # + the study's AP
  python scripts/invariance_table.py REPORTS --by_symmetry   # R under each grid symmetry

REPORTS holds one `python -m sphere_jax.cli.invariance` output per study run, laid out as the
study lays out its runs: `REPORTS/<variant>/seed<k>/invariance.json`. Every figure is a run's
own median over its records (the summary's `all` entry, never recomputed), and a row prints the
mean ± sample std of those medians over its seeds with their min–max range, so a row's spread is
the seed's effect, as in docs/ablations.md. With `--study`, the 5deg2cm and 10deg5cm AP of the
same runs are read from the study's `table.json` beside them.

Columns: the Haar rotations of the cloud (RANSAC-Umeyama's R, the all-pairs fit's R, the NOCS'
relative error), the grid's exact symmetries (R, NOCS) and the yaw renders (R(turned) against
turn x R(base), and the base render's error against its ground truth). `--by_symmetry` prints
instead, per row and per non-identity element of the grid's symmetry group, the median of R(g p')
against g R(p') over that element's records (the split's `rotation_index`), over seeds as above.
"""

import argparse
import json
import os
import statistics
import sys

# (header, summary set, figure, format)
COLUMNS = (
  ("Haar: R", "haar", "rotation_deg", ".1f"),
  ("Haar: all-pairs fit", "haar", "rotation_all_pairs_deg", ".1f"),
  ("Haar: NOCS", "haar", "anchor:nocs", ".2f"),
  ("symmetries: R", "symmetries", "rotation_deg", ".1f"),
  ("symmetries: NOCS", "symmetries", "anchor:nocs", ".2f"),
  ("renders: R", "render", "equivariance_deg", ".1f"),
  ("renders: error", "render", "error_base_deg", ".1f"),
)
AP = ("5deg2cm", "10deg5cm")


def seed_dirs(reports: str) -> dict[str, dict[int, str]]:
  """{variant: {seed: invariance.json}} for every finished report under `reports` (not empty)."""
  found: dict[str, dict[int, str]] = {}
  for variant in sorted(os.listdir(reports)):
    vdir = os.path.join(reports, variant)
    if not os.path.isdir(vdir):
      continue
    for name in os.listdir(vdir):
      path = os.path.join(vdir, name, "invariance.json")
      if name.startswith("seed") and name[4:].isdigit() and os.path.isfile(path):
        found.setdefault(variant, {})[int(name[4:])] = path
  if not found:
    raise FileNotFoundError(f"{reports}: no <variant>/seed<k>/invariance.json under it")
  return found


def spread(values: list[float]) -> dict:
  std = statistics.stdev(values) if len(values) > 1 else 0.0  # sample std (ddof 1), as the study
  return {"n": len(values), "mean": statistics.fmean(values), "std": std, "min": min(values),
          "max": max(values)}


def cell_text(s: dict | None, fmt: str) -> str:
  if s is None:
    return "-"
  if s["n"] == 1:
    return format(s["mean"], fmt)
  return (f"{s['mean']:{fmt}} ± {s['std']:{fmt}} "
          f"({s['min']:{fmt}}–{s['max']:{fmt}})")


def median_of(summary: dict, group: str, figure: str) -> float | None:
  entry = summary.get(group, {}).get("all", {}).get(figure)
  return None if entry is None else float(entry["median"])


def study_ap(study: str, variant: str, seeds: list[int]) -> dict[str, dict | None]:
  """The AP of the same seeds from the runs' eval/metrics.json (class mean, in %)."""
  out: dict[str, dict | None] = {}
  for metric in AP:
    values = []
    for seed in seeds:
      path = os.path.join(study, variant, f"seed{seed}", "eval", "metrics.json")
      if os.path.isfile(path):
        with open(path) as f:
          values.append(float(json.load(f)["metrics"][metric]["mean"]))
    out[metric] = spread(values) if values else None
  return out


def render(reports: str, study: str | None = None) -> str:
  runs = seed_dirs(reports)
  header = ["row", "grid, cells", "seeds"] + [c[0] for c in COLUMNS]
  if study:
    header += list(AP)
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * 2 + ":-:|" * (len(header) - 2)]
  for variant, by_seed in runs.items():
    seeds = sorted(by_seed)
    summaries = []
    for seed in seeds:
      with open(by_seed[seed]) as f:
        summaries.append(json.load(f)["summary"])
    grid = summaries[0]["grid"]
    cells = [variant, f"{grid['name']}, {grid['cells']}", ",".join(map(str, seeds))]
    for _, group, figure, fmt in COLUMNS:
      values = [median_of(s, group, figure) for s in summaries]
      values = [v for v in values if v is not None]
      cells.append(cell_text(spread(values) if values else None, fmt))
    if study:
      ap = study_ap(study, variant, seeds)
      cells += [cell_text(ap[m], ".1f") for m in AP]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def render_by_symmetry(reports: str) -> str:
  runs = seed_dirs(reports)
  lines = ["| row | symmetry | seeds | R (median) |", "|---|---|:-:|:-:|"]
  for variant, by_seed in runs.items():
    medians: dict[str, list[float]] = {}
    for seed in sorted(by_seed):
      with open(by_seed[seed]) as f:
        result = json.load(f)
      names = result["summary"]["grid"]["symmetries"]
      records = result["split"]["symmetries"]
      for index, name in enumerate(names):
        pairs = zip(records["rotation_deg"], records["rotation_index"])
        values = [r for r, i in pairs if i == index]
        if values:  # the identity has no records
          medians.setdefault(name, []).append(statistics.median(values))
    for name, values in medians.items():
      lines.append(f"| {variant} | {name} | {len(values)} | {cell_text(spread(values), '.1f')} |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("reports", help="REPORTS/<variant>/seed<k>/invariance.json")
  parser.add_argument("--study", help="the study folder of the same runs (adds their AP)")
  parser.add_argument("--by_symmetry", action="store_true", help="R under each grid symmetry")
  args = parser.parse_args(argv)
  try:
    if args.by_symmetry:
      print(render_by_symmetry(args.reports))
    else:
      print(render(args.reports, args.study))
  except (FileNotFoundError, KeyError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
