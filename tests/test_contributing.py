"""Tests of CONTRIBUTING.md: its three examples work as it says, and its links resolve.

Each example in docs/examples/ registers a loss, a grid or an image backbone under a new name;
CONTRIBUTING.md quotes each file verbatim, and one config line selects it. The examples are
imported once per process (registration is global and refuses a second registration).
"""

import importlib.util
import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import train_worker
from flax import nnx

from sphere_jax import losses
from sphere_jax.geometry import grids
from sphere_jax.models import build, image_features
from sphere_jax.models.spherepose import TRAINABLE, count_params

REPO = train_worker.REPO_ROOT
EXAMPLES = ("losses", "grids", "backbones")  # docs/examples/my_fork/<name>.py


def _example(name: str):
  """docs/examples/<name>.py, imported once (its registration runs once)."""
  module_name = f"_sphere_jax_example_{name}"
  if module_name not in sys.modules:
    path = os.path.join(REPO, "docs", "examples", "my_fork", f"{name}.py")
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[module_name] = module
  return sys.modules[module_name]


def _read(*parts: str) -> str:
  with open(os.path.join(REPO, *parts)) as f:
    return f.read()


# --- The document --------------------------------------------------------------------------


def test_contributing_quotes_each_example_verbatim():
  blocks = re.findall(r"```python\n(.*?)```", _read("CONTRIBUTING.md"), re.S)
  for name in EXAMPLES:
    text = _read("docs", "examples", "my_fork", f"{name}.py")
    assert text in blocks, f"my_fork/{name}.py is not quoted as it is"


DOCS = ["README.md", "architecture.md", "decisions.md", "conventions.md", "jax_stack.md"]


@pytest.mark.parametrize("doc", ["CONTRIBUTING.md"] + [f"docs/{name}" for name in DOCS])
def test_relative_links_resolve(doc):
  text = _read(doc)
  targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
  assert targets, f"{doc} links nothing"
  base = os.path.dirname(os.path.join(REPO, doc))
  missing = [t for t in targets if "://" not in t and not os.path.exists(os.path.join(base, t))]
  assert not missing, f"{doc} links files that do not exist: {missing}"


def test_test_files_named_in_contributing_exist():
  named = set(re.findall(r"tests/test_\w+\.py", _read("CONTRIBUTING.md")))
  assert named
  assert all(os.path.exists(os.path.join(REPO, t)) for t in named), named


def _repo_text_files() -> list[str]:
  """Tracked and new (not ignored) .py / .md / .sh / .toml files, relative to the repo root."""
  listed = subprocess.run(
    ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
    cwd=REPO,
    capture_output=True,
    text=True,
    check=True,
  ).stdout.split()
  return [f for f in listed if f.endswith((".py", ".md", ".sh", ".toml")) and os.path.isfile(
    os.path.join(REPO, f))]  # fmt: skip


def _slug(heading: str) -> str:
  """GitHub's anchor of a markdown heading."""
  return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_docs_pointers_name_existing_files_and_sections():
  pointers = set()
  for path in _repo_text_files():
    pointers |= set(re.findall(r"(?<![\w:/.-])docs/(\w+\.md)(?:#([\w-]+))?", _read(path)))
  assert ("decisions.md", "the-model") in pointers  # the code does point here
  for name, anchor in sorted(pointers):
    assert os.path.exists(os.path.join(REPO, "docs", name)), f"docs/{name} does not exist"
    if anchor:
      slugs = {_slug(h) for h in re.findall(r"^#+ (.+)$", _read("docs", name), re.M)}
      assert anchor in slugs, f"docs/{name}#{anchor}: no such section"


# Words that only make sense beside this repository: files outside it, LaTeX labels.
_OUTSIDE = ["DES" + "IGN.md", "predecessors" + ".md", "jax-" + "notes", "../" + "shared"]
_LABELS = [r"\bissue [0-9]", r"Table [a-z]+_[a-z_]+\b", r"Table " + "fps", r"\beq:[a-z]"]
_LABELS += [r"\bDES" + r"IGN\b", "predecessors" + " §"]  # split so this file passes itself


def test_no_file_cites_what_is_not_in_the_repository():
  hits = []
  for path in _repo_text_files():
    for number, line in enumerate(_read(path).splitlines(), 1):
      if any(word in line for word in _OUTSIDE) or any(re.search(p, line) for p in _LABELS):
        hits.append(f"{path}:{number}: {line.strip()}")
  assert not hits, "\n".join(hits)


# --- Add a loss ----------------------------------------------------------------------------


def test_example_loss_is_registered_and_matches_numpy():
  example = _example("losses")
  assert losses.get("squared_l2") is example.squared_l2 and "squared_l2" in losses.names()
  rng = np.random.default_rng(0)
  pred, target = rng.normal(size=(2, 7, 3))
  want = np.mean(np.sum((pred - target) ** 2, axis=-1))  # float64 oracle
  got = example.squared_l2(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32))
  np.testing.assert_allclose(float(got), want, rtol=1e-5)
  # d/dpred = 2 (pred - target) / M: finite, and 0 at zero error.
  grad = jax.grad(example.squared_l2)(jnp.asarray(target, jnp.float32), jnp.asarray(target))
  np.testing.assert_array_equal(np.asarray(grad), 0.0)


def test_one_config_line_trains_with_the_example_loss(tmp_path, tmp_path_factory, monkeypatch):
  from sphere_jax.train import loop

  _example("losses")
  requested = []
  real_get = losses.get

  def recording_get(name):
    requested.append(name)
    return real_get(name)

  monkeypatch.setattr(losses, "get", recording_get)
  root = train_worker.synthetic_root(str(tmp_path_factory.getbasetemp()))  # shared, cached
  workdir = str(tmp_path / "run")
  config = train_worker.tiny_config(root, workdir)
  config.loss.name = "squared_l2"  # the one line
  loop.train(config, workdir, stop_after=3, progress=False)

  assert "squared_l2" in requested, "the train step never asked for the configured loss"
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  assert [r["step"] for r in rows] == [2, 3]
  for row in rows:
    assert np.isfinite(row["loss"]) and np.isfinite(row["corr"])
    # Unit NOCS vectors: a squared L2 error lies in [0, 4]; > 0 for an untrained network.
    assert 0 < row["corr"] <= 4


def test_config_check_accepts_the_registered_loss():
  from sphere_jax import config as config_lib

  _example("losses")
  c = config_lib.default_config()
  c.loss.name = "squared_l2"
  config_lib.validate(c)  # train.py checks the config before any work
  config_lib.check_registered(c)  # and the names it uses, once its extensions are imported
  c.loss.name = "not_registered"
  with pytest.raises(ValueError, match="loss.name='not_registered' is not registered"):
    config_lib.check_registered(c)


@pytest.mark.parametrize(
  "field, value, example",
  [("grid", "icosahedron", "grids"), ("image_features", "patch_conv", "backbones")],
)
def test_config_check_accepts_registered_grids_and_backbones(field, value, example):
  from sphere_jax import config as config_lib

  _example(example)
  c = config_lib.default_config()
  c.model[field] = value
  config_lib.validate(c)
  config_lib.check_registered(c)
  c.model[field] = "not_registered"
  with pytest.raises(ValueError, match=f"model.{field}='not_registered' is not registered"):
    config_lib.check_registered(c)


# --- Add a grid ----------------------------------------------------------------------------


def test_example_grid_is_an_icosahedron_with_nearest_vertex_cells():
  _example("grids")
  grid = grids.get("icosahedron")
  assert "icosahedron" in grids.names() and grid.num_cells == 12
  a = np.asarray(grid.anchors, np.float64)
  np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
  # Icosahedron: every vertex has exactly 5 nearest neighbours, at arctan(2) = 63.43 deg.
  angles = np.degrees(np.arccos(np.clip(a @ a.T, -1, 1)))
  np.fill_diagonal(angles, np.inf)
  assert np.all(np.sum(np.abs(angles - np.degrees(np.arctan(2))) < 1e-3, axis=1) == 5)
  assert np.all(angles > 63.4)

  xyz = np.random.default_rng(1).normal(size=(2000, 3))
  cells = np.asarray(grid.cell_of(jnp.asarray(xyz, jnp.float32)))
  scores = xyz / np.linalg.norm(xyz, axis=1, keepdims=True) @ a.T  # float64 oracle
  top2 = np.sort(scores, axis=1)[:, -2:]
  clear = top2[:, 1] - top2[:, 0] > 1e-5
  np.testing.assert_array_equal(cells[clear], scores.argmax(axis=1)[clear])
  np.testing.assert_array_equal(np.asarray(grid.cell_of(jnp.asarray(a, jnp.float32))), range(12))
  bad = jnp.asarray([[np.nan, 0.0, 1.0], [np.inf, 0.0, 0.0]], jnp.float32)
  np.testing.assert_array_equal(np.asarray(grid.cell_of(bad)), [-1, -1])


def test_registering_a_taken_grid_name_or_a_bad_factory_fails():
  _example("grids")
  with pytest.raises(ValueError, match="already exists"):
    grids.register("healpix")(lambda **_: None)
  with pytest.raises(ValueError, match="already exists"):
    grids.register("icosahedron")(lambda **_: None)
  with pytest.raises(ValueError, match="unit vectors"):
    grids.voronoi_grid("bad", np.ones((4, 3)))


def _tiny_model_config(**changes):
  cfg = train_worker.tiny_config("unused").model
  cfg.point_backbone = "none"  # keeps the forward passes below cheap
  cfg.update(changes)
  return cfg


def _inputs(batch=2, n=64, crop=32, seed=0):
  rng = np.random.default_rng(seed)
  points = rng.normal(size=(batch, n, 3)) * 0.2
  return (
    jnp.asarray(points, jnp.float32),
    jnp.asarray(rng.uniform(size=(batch, n, 3)), jnp.float32),
    jnp.asarray(rng.integers(0, crop * crop, size=(batch, n)), jnp.int32),
    jnp.asarray(rng.integers(0, 256, size=(batch, crop, crop, 3)), jnp.uint8),
  )


def _jitted_forward(model):
  """(params -> NOCS, params) of `model` as one jitted function of its trainable parameters."""
  graphdef, params, rest = nnx.split(model, TRAINABLE, ...)
  return jax.jit(lambda p, *inputs: nnx.merge(graphdef, p, rest)(*inputs)), params


def test_one_config_line_builds_the_model_on_the_example_grid():
  _example("grids")
  cfg = _tiny_model_config()
  cfg.grid = "icosahedron"  # the one line
  model = build.rotation_model(cfg, rngs=nnx.Rngs(0))
  assert model.num_cells == 12 and model.encoder.pos_embed.shape == (12, cfg.width)
  np.testing.assert_array_equal(np.asarray(model.anchors), grids.get("icosahedron").anchors)
  forward, params = _jitted_forward(model)
  nocs = forward(params, *_inputs())
  assert nocs.shape == (2, 12, 3)
  np.testing.assert_allclose(np.linalg.norm(np.asarray(nocs), axis=-1), 1.0, atol=1e-5)


# --- Add an image backbone -----------------------------------------------------------------


def test_one_config_line_builds_the_model_with_the_example_backbone():
  example = _example("backbones")
  assert "patch_conv" in image_features.backbone_names()
  cfg = _tiny_model_config()
  cfg.image_features = "patch_conv"  # the one line
  # An 8 x 8 x 3 -> 32 convolution with bias, and 32 more fusion inputs of width C.
  extra = 8 * 8 * 3 * example.WIDTH + example.WIDTH + example.WIDTH * cfg.width
  plain_cfg = _tiny_model_config(image_features="none")
  make = lambda c: nnx.eval_shape(lambda: build.rotation_model(c, rngs=nnx.Rngs(0)))
  abstract = [make(c) for c in (cfg, plain_cfg)]
  assert count_params(abstract[0]) - count_params(abstract[1]) == extra

  model = build.rotation_model(cfg, rngs=nnx.Rngs(0))
  points, rgb, pixels, image = _inputs()
  forward, params = _jitted_forward(model)
  # The image reaches the prediction, and its convolution is among the trained parameters
  # with a non-zero gradient.
  other = jnp.asarray(255 - np.asarray(image), jnp.uint8)
  assert not np.allclose(forward(params, points, rgb, pixels, image),
                         forward(params, points, rgb, pixels, other))  # fmt: skip
  loss = lambda p: jnp.sum(forward(p, points, rgb, pixels, image)[..., 0])
  kernel_grad = jax.grad(loss)(params)["image_backbone"]["conv"]["kernel"]
  assert kernel_grad.shape == (8, 8, 3, example.WIDTH)
  assert np.any(np.asarray(jax.tree.leaves(kernel_grad)[0]) != 0)


def test_registering_a_taken_backbone_name_fails():
  _example("backbones")
  for name in ("dinov2", "patch_conv"):
    with pytest.raises(ValueError, match="already exists"):
      image_features.register_image_backbone(name)(lambda cfg, *, rngs: (None, 0))
  with pytest.raises(ValueError, match="patch_conv"):  # the error lists registered names
    image_features.build_image_backbone("nope", _tiny_model_config(), rngs=nnx.Rngs(0))
