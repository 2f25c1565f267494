"""Parameter table of a config's model, per component, against the paper's parameter/speed table.

  python -m sphere_jax.models.summary                       # configs/real275.py, L = 2, 4, 6, 8
  python -m sphere_jax.models.summary --config configs/synthetic.py --layers 2

Models are built abstractly (`nnx.eval_shape`), so this allocates and initialises nothing.
The paper's totals grow by 0.4 M per two encoder layers, as ours do (198,272 per layer at
C = 128), so the constant ~0.065 M by which ours fall short lies outside the encoder: in the
heads the paper does not size (docs/fidelity.md, "Parameter totals").
"""

import argparse
import os

from flax import nnx

from sphere_jax.config import load_config_file
from sphere_jax.models.spherepose import FROZEN, PoseModel, count_params

# The paper's parameter/speed table: total parameters (M) by encoder depth.
PAPER_TOTAL_M = {2: 25.7, 4: 26.1, 6: 26.5, 8: 26.9}
PAPER_CONFIG = os.path.join(
  os.path.dirname(os.path.abspath(__file__)), "..", "..", "configs", "real275.py"
)


def component_counts(model: PoseModel) -> dict[str, int]:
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


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument(
    "--config", default=None, help="config file (default: configs/real275.py, the paper's)"
  )
  parser.add_argument("--layers", default="2,4,6,8", help="encoder depths L to tabulate")
  args = parser.parse_args(argv)
  config = load_config_file(PAPER_CONFIG if args.config is None else args.config)
  rows = []
  for layers in (int(x) for x in args.layers.split(",")):
    cfg = config.model.copy_and_resolve_references()
    cfg.num_layers = layers
    model = nnx.eval_shape(lambda cfg=cfg: PoseModel(cfg, rngs=nnx.Rngs(params=0, dropout=1)))
    rows.append((layers, component_counts(model)))
  names = list(rows[0][1])
  print("| L | " + " | ".join(names) + " | paper total |")
  print("|" + "---|" * (len(names) + 2))
  for layers, counts in rows:
    paper = PAPER_TOTAL_M.get(layers)
    paper_text = f"{paper} M" if paper is not None and args.config is None else "-"
    print(f"| {layers} | " + " | ".join(f"{counts[n]:,}" for n in names) + f" | {paper_text} |")


if __name__ == "__main__":
  main()
