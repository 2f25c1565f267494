"""Parameter table of a config's model, per component, against the paper's parameter/speed table.

`python -m sphere_jax.cli.summary` prints it (sphere_jax/cli/summary.py). Models are built
abstractly (`nnx.eval_shape`), so this allocates and initialises nothing. The paper's totals
grow by 0.4 M per two encoder layers, as ours do (198,272 per layer at C = 128), so the
constant ~0.065 M by which ours fall short lies outside the encoder: in the heads the paper does
not size (docs/fidelity.md, "Parameter totals").
"""

from typing import TYPE_CHECKING

if TYPE_CHECKING:
  from sphere_jax.models.spherepose import PoseModel

# The paper's parameter/speed table: total parameters (M) by encoder depth.
PAPER_TOTAL_M = {2: 25.7, 4: 26.1, 6: 26.5, 8: 26.9}


def component_counts(model: "PoseModel") -> dict[str, int]:
  from sphere_jax.models.spherepose import FROZEN, count_params  # JAX: not imported for --help

  rot = model.rotation
  parts = {
    "image backbone": rot.image_backbone,
    "point backbone": rot.point_backbone,
    "fusion": rot.fuse,
    "encoder": rot.encoder,
    "NOCS head": (rot.head_hidden, rot.head_out),
    "t/s net": model.ts,
  }
  counts = {}
  for name, part in parts.items():
    members = part if isinstance(part, tuple) else (part,)
    counts[name] = sum(count_params(p) for p in members if p is not None)
  counts["total"] = count_params(model)
  counts["frozen"] = count_params(model, FROZEN)
  return counts


def table_rows(model_config, layers: list[int]) -> list[tuple[int, dict[str, int]]]:
  """(L, component counts) per encoder depth L of `model_config` (a config's model section)."""
  from flax import nnx

  from sphere_jax.models import build

  rows = []
  for depth in layers:
    cfg = model_config.copy_and_resolve_references()
    cfg.num_layers = depth
    model = nnx.eval_shape(
      lambda cfg=cfg: build.pose_model(cfg, rngs=nnx.Rngs(params=0, dropout=1))
    )
    rows.append((depth, component_counts(model)))
  return rows


def render(rows: list[tuple[int, dict[str, int]]], paper: bool) -> str:
  """The markdown table of `table_rows`, the paper's totals beside it when `paper`."""
  names = list(rows[0][1])
  lines = ["| L | " + " | ".join(names) + " | paper total |", "|" + "---|" * (len(names) + 2)]
  for depth, counts in rows:
    total = PAPER_TOTAL_M.get(depth) if paper else None
    total_text = "-" if total is None else f"{total} M"
    lines.append(
      f"| {depth} | " + " | ".join(f"{counts[n]:,}" for n in names) + f" | {total_text} |"
    )
  return "\n".join(lines)


if __name__ == "__main__":  # the tool moved to sphere_jax/cli/ (docs/architecture.md#command-lines)
  raise SystemExit("error: this module is the library of `python -m sphere_jax.cli.summary`"
                   " (or `sphere-jax summary`): run that")
