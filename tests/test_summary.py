"""The parameter-table command prints the paper's component counts and consistent totals."""

from sphere_jax.cli import summary as summary_cli
from sphere_jax.models import summary


def _table(capsys, argv) -> list[tuple[int, dict[str, int], str]]:
  """(L, counts by component, paper column) per printed row."""
  assert summary_cli.main(argv) == 0
  header, _, *rows = capsys.readouterr().out.strip().splitlines()
  names = [c.strip() for c in header.strip("|").split("|")]
  table = []
  for row in rows:
    values = [c.strip() for c in row.strip("|").split("|")]
    counts = {n: int(v.replace(",", "")) for n, v in zip(names[1:-1], values[1:-1])}
    table.append((int(values[0]), counts, values[-1]))
  return table


def _counts(capsys, argv):
  ((_, counts, paper),) = _table(capsys, argv)
  return counts, paper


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


def test_default_tabulates_the_papers_depths(capsys):
  table = _table(capsys, [])
  assert [(depth, paper) for depth, _, paper in table] == [
    (2, "25.7 M"), (4, "26.1 M"), (6, "26.5 M"), (8, "26.9 M")
  ]  # fmt: skip
  encoders = [counts["encoder"] for _, counts, _ in table]
  # 198,272 parameters per encoder layer at C = 128 (the paper's totals: 0.4 M per two layers).
  assert [b - a for a, b in zip(encoders, encoders[1:])] == [2 * 198_272] * 3


def test_pointnet2_ablation_count_is_the_papers(capsys):
  # A --config.a.b override reaches the model, and takes the paper's totals off the table.
  counts, paper = _counts(
    capsys, ["--config.model.point_backbone=pointnet2", "--layers", "2"]
  )  # fmt: skip
  assert counts["point backbone"] == 1_391_104  # PointNet++, the paper's table
  assert paper == "-"
  # The paper's file named explicitly is still the paper config; with an arg it is another.
  assert _counts(capsys, ["--config", "configs/real275.py", "--layers=2"])[1] == "25.7 M"
  assert _counts(capsys, ["--config", "configs/real275.py:loss=l2", "--layers=2"])[1] == "-"


def test_config_overrides_reach_the_model(capsys):
  base = ["--config", "configs/synthetic.py"]
  ((depth, counts, paper),) = _table(capsys, base)
  assert depth == 2 and paper == "-"  # the config's own depth; no paper row beside it
  ((_, no_encoder, _),) = _table(capsys, [*base, "--config.model.num_layers=0"])
  # A pre-norm transformer layer at width C, MLP ratio 4: attention 4C^2 + 4C, MLP 8C^2 + 5C,
  # two LayerNorms 4C; 12C^2 + 13C = 198,272 at the paper's C = 128, here C = 64.
  assert counts["encoder"] - no_encoder["encoder"] == 2 * (12 * 64**2 + 13 * 64)
  assert counts["total"] - no_encoder["total"] == counts["encoder"] - no_encoder["encoder"]
  ((_, wide, _),) = _table(capsys, [*base, "--config.model.width=128"])
  assert wide["total"] > counts["total"]


def test_the_command_line_knows_the_papers_depths_without_importing_jax():
  assert summary_cli.PAPER_LAYERS == tuple(sorted(summary.PAPER_TOTAL_M))
