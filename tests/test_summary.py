"""The parameter-table command prints the paper's component counts and consistent totals."""

from sphere_jax.models import summary


def _counts(capsys, argv):
  summary.main(argv)
  header, _, row = capsys.readouterr().out.strip().splitlines()
  names = [c.strip() for c in header.strip("|").split("|")]
  values = [c.strip() for c in row.strip("|").split("|")]
  return {n: int(v.replace(",", "")) for n, v in zip(names[1:-1], values[1:-1])}, values[-1]


def test_summary_prints_components_that_add_up(capsys):
  counts, paper = _counts(capsys, ["--layers", "6"])  # default: configs/real275.py
  assert counts["image backbone"] == 22_056_576  # DINOv2 ViT-S/14
  assert counts["point backbone"] == 1_389_664  # ColorPointNet++, the paper's table
  # The paper configs' per-category NOCS head (DPDN / AG-Pose): Dense(128, 128) + GELU +
  # Dense(128, 3 x 6 categories).
  assert counts["NOCS head"] == (128 * 128 + 128) + (128 * 18 + 18)
  parts = ("image backbone", "point backbone", "fusion", "encoder", "NOCS head", "t/s net")
  assert sum(counts[p] for p in parts) == counts["total"]
  assert abs(counts["total"] / 1e6 - 26.5) < 0.15 and paper == "26.5 M"


def test_pointnet2_ablation_count_is_the_papers(capsys):
  counts, _ = _counts(
    capsys, ["--config", "configs/ablations/backbone_pointnet2.py", "--layers", "2"]
  )
  assert counts["point backbone"] == 1_391_104  # PointNet++, the paper's table
