"""The parameter-table command prints the paper's component counts and consistent totals."""

from sphere_jax.models import summary


def test_summary_prints_components_that_add_up(capsys):
  summary.main(["--layers", "6"])
  out = capsys.readouterr().out
  header, _, row = out.strip().splitlines()
  names = [c.strip() for c in header.strip("|").split("|")]
  values = [c.strip() for c in row.strip("|").split("|")]
  counts = {n: int(v.replace(",", "")) for n, v in zip(names[1:-1], values[1:-1])}
  assert counts["image backbone"] == 22_056_576  # DINOv2 ViT-S/14
  assert counts["point backbone"] == 1_389_664  # ColorPointNet++, the paper's table
  parts = ("image backbone", "point backbone", "fusion", "encoder", "NOCS head", "t/s net")
  assert sum(counts[p] for p in parts) == counts["total"]
  assert abs(counts["total"] / 1e6 - 26.5) < 0.15 and values[-1] == "26.5 M"
