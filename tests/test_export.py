"""Tests of sphere_jax/inference/export.py and export_runtime.py: the serialised inference path.

A tiny freshly initialised model (no training needed: agreement does not depend on the weights)
is exported once per module, with the number of instances symbolic.
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
import train_worker
from flax import nnx

from sphere_jax import compile_cache, inference
from sphere_jax.cli import export as export_cli
from sphere_jax.config import write_config
from sphere_jax.inference import export, export_runtime
from sphere_jax.models import build, functional

RUNTIME = os.path.join(train_worker.REPO_ROOT, "sphere_jax", "inference", "export_runtime.py")


def _config():
  config = train_worker.tiny_config("/nonexistent")  # the data root is never read here
  config.eval.batch_size = 4
  return config


def _model(config):
  model = build.pose_model(config.model, rngs=nnx.Rngs(params=3, dropout=4))
  model_def, params, frozen, batch_stats = functional.split_model(model)
  return model_def, params, frozen, batch_stats


def _image(num=3, seed=0):
  """Boxes of planar depth: (rgb, depth, intrinsics, masks, class_ids)."""
  rng = np.random.default_rng(seed)
  h, w = 96, 128
  depth = np.zeros((h, w), np.float32)
  masks = np.zeros((num, h, w), bool)
  for j in range(num):
    y1, x1 = 5 + 25 * (j % 3), 5 + 40 * (j // 3)
    masks[j, y1 : y1 + 20, x1 : x1 + 30] = True
    depth[y1 : y1 + 20, x1 : x1 + 30] = 0.5 + 0.1 * j + 0.01 * rng.random((20, 30))
  rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
  return rgb, depth, (120.0, 121.0, 64.0, 48.0), masks, np.arange(num) % 6


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
  config = _config()
  predictor = inference.Predictor(config, *_model(config))
  path = str(tmp_path_factory.mktemp("export") / "model.jaxexport")
  export.write(path, *export.export_predictor(predictor, ("cpu", "cuda")))
  return predictor, path


def test_exported_and_live_predictions_agree(exported):
  predictor, path = exported
  loaded = inference.load_exported(path)
  assert loaded.config is None and loaded.class_names == predictor.class_names
  image = _image(4)  # one full chunk: the bucket every test of this module compiles
  live = predictor.predict(*image)
  out = loaded.predict(*image)
  for a, b in zip(live, out):
    for name, x, y in zip(inference.PosePrediction._fields, a, b):
      np.testing.assert_allclose(y, x, atol=1e-5, rtol=0, err_msg=name)


def test_metadata_says_what_the_artefact_expects(exported):
  predictor, path = exported
  with open(path + ".json") as f:
    meta = json.load(f)
  assert meta["platforms"] == ["cpu", "cuda"]
  assert [i["name"] for i in meta["inputs"]] == list(inference.INPUT_NAMES)
  assert meta["inputs"][0] == {"name": "points", "shape": ["B", 128, 3], "dtype": "float32"}
  assert meta["inputs"][3]["shape"] == ["B", 32, 32, 3] and meta["inputs"][3]["dtype"] == "uint8"
  assert meta["num_points"] == 128 and meta["crop_size"] == 32
  assert meta["class_names"] == list(predictor.class_names)
  assert meta["eval"]["ransac_hypotheses"] == 16 and meta["jax_version"] == jax.__version__
  # The same document is inside the artefact.
  assert export_runtime.load(path).metadata == meta


def test_artefact_runs_in_a_process_with_only_jax_and_numpy(exported, tmp_path):
  predictor, path = exported
  samples = _samples(predictor, 4)
  inputs = inference.model_inputs(samples, predictor.seed)
  want = predictor._run(inputs)
  np.savez(tmp_path / "inputs.npz", *inputs)
  code = f"""
import importlib.util, sys
import numpy as np
spec = importlib.util.spec_from_file_location("export_runtime", {RUNTIME!r})
runtime = importlib.util.module_from_spec(spec)
spec.loader.exec_module(runtime)
model = runtime.load({path!r})
with np.load({str(tmp_path / "inputs.npz")!r}) as f:
  inputs = [f[f"arr_{{i}}"] for i in range(6)]
out = model.run(*inputs)
np.savez({str(tmp_path / "out.npz")!r}, **out)
banned = ("sphere_jax", "flax", "optax", "orbax", "grain", "ml_collections", "cv2", "torch")
print(sorted({{m.split(".")[0] for m in sys.modules if m.split(".")[0] in banned}}))
"""
  # The suite's compile cache (tests/conftest.py): the executable this process compiled for the
  # same exported function is read from it, not compiled again.
  env = train_worker.subprocess_env(compile_cache.resolve_dir() or str(tmp_path), num_devices=1)
  env.pop("PYTHONPATH")  # not even importable
  done = subprocess.run(
    [sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=str(tmp_path)
  )
  assert done.returncode == 0, done.stderr
  assert done.stdout.strip().splitlines()[-1] == "[]"
  with np.load(tmp_path / "out.npz") as got:
    for name, value in zip(inference.PosePrediction._fields, want):
      np.testing.assert_allclose(got[name], value, atol=1e-5, rtol=0, err_msg=name)


def _samples(predictor, num):
  from sphere_jax.data import eval_sampling
  from sphere_jax.data.types import InstanceRecord

  rgb, depth, k, masks, ids = _image(num)
  out = []
  for j, mask in enumerate(masks):
    ys, xs = np.nonzero(mask)
    box = np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], np.int32)
    record = InstanceRecord(
      "<test>", rgb, depth, mask, np.asarray(k, np.float32), box, int(ids[j]),
      np.eye(3, dtype=np.float32), np.zeros(3, np.float32), np.zeros(3, np.float32), False, True,
    )  # fmt: skip
    out.append(eval_sampling.sample_for_eval(record, predictor.num_points, predictor.crop_size, 0))
  return out


def test_runtime_names_bad_inputs_and_files(exported, tmp_path):
  _, path = exported
  model = export_runtime.load(path)
  good = inference.model_inputs(_samples(inference.load_exported(path), 2), 0)
  with pytest.raises(export_runtime.ExportError, match="input 'points' must be float32"):
    model.run(good[0].astype(np.float64), *good[1:])
  with pytest.raises(export_runtime.ExportError, match=r"input 'seed' .*same for every input"):
    model.run(*good[:5], good[5][:1])
  with pytest.raises(export_runtime.ExportError, match="run takes"):
    model.run(*good[:5])
  junk = tmp_path / "junk.jaxexport"
  junk.write_bytes(b"not a zip")
  with pytest.raises(export_runtime.ExportError, match="junk.jaxexport is not a sphere-jax"):
    export_runtime.load(str(junk))
  # A pickle inside is never unpickled (allow_pickle=False): refused, not run.
  evil = tmp_path / "evil.jaxexport"
  with open(evil, "wb") as f:
    np.savez(f, metadata=np.array([{"format": export_runtime.FORMAT}], object))
  with pytest.raises(export_runtime.ExportError, match="evil.jaxexport is not a sphere-jax"):
    export_runtime.load(str(evil))


def _damaged_copy(path, out, change):
  """A copy of the artefact at `path` with its arrays passed through change(dict) -> dict."""
  with np.load(path, allow_pickle=False) as files:
    arrays = {name: files[name] for name in files.files}
  with open(out, "wb") as f:
    np.savez(f, **change(arrays))
  return str(out)


def test_a_damaged_artefact_is_named_at_load_never_at_the_first_image(exported, tmp_path):
  """Truncated, garbled, reshaped or NaN weights: each an ExportError naming the file, raised
  by load (before any image), not an error of XLA's that blames the input."""
  _, path = exported
  data = open(path, "rb").read()
  cut = tmp_path / "cut.jaxexport"
  cut.write_bytes(data[: len(data) // 2])
  garbled = lambda a: {**a, "function": np.frombuffer(  # noqa: E731
    bytes(b ^ 0x5A for b in a["function"].tobytes()), np.uint8)}  # fmt: skip
  reshaped = lambda a: {**a, "weight_00003": a["weight_00003"].reshape(-1)}  # noqa: E731
  nan = lambda a: {**a, "weight_00002": a["weight_00002"] * np.nan}  # noqa: E731
  cases = {
    str(cut): r"cut\.jaxexport is not a sphere-jax exported model, or is damaged",
    _damaged_copy(path, tmp_path / "garbled.jaxexport", garbled):
      r"garbled\.jaxexport: its serialized function does not read .*the file is damaged",
    _damaged_copy(path, tmp_path / "reshaped.jaxexport", reshaped):
      r"reshaped\.jaxexport: weight_00003 is float32 \(\d+,\), but its function takes",
    _damaged_copy(path, tmp_path / "nan.jaxexport", nan):
      r"nan\.jaxexport: weight_00002 .* holds \d+ NaN or inf values: the model is damaged",
  }  # fmt: skip
  for damaged, message in cases.items():
    with pytest.raises(export_runtime.ExportError, match=message):
      inference.load_exported(damaged)


def test_nan_weights_of_a_checkpoint_are_refused_naming_the_parameter():
  weights = {"params": {"encoder": {"w": np.ones(3, np.float32)}}, "batch_stats": {}}
  inference.check_finite_weights(weights, "checkpoint w/checkpoints/8")  # finite: fine
  weights["params"]["encoder"]["w"][1] = np.inf
  with pytest.raises(ValueError, match=r"checkpoint w/checkpoints/8: parameter "
                     r"\['params'\]\['encoder'\]\['w'\] \(3,\) holds 1 NaN or inf"):  # fmt: skip
    inference.check_finite_weights(weights, "checkpoint w/checkpoints/8")


def test_export_cli_on_a_workdir(tmp_path, capsys):
  """`python -m sphere_jax.cli.export --workdir W --out F`: from a checkpoint written the way the
  training loop writes one (a TrainState under <step>/state)."""
  from sphere_jax.train import checkpoint as ckpt_lib
  from sphere_jax.train import state as state_lib

  config = _config()
  workdir = str(tmp_path / "run")
  _, state, _ = state_lib.create_train_state(config, state_lib.build_model(config))
  checkpointer = ckpt_lib.Checkpointer(f"{workdir}/checkpoints", every=1, keep=1, with_data=False)
  checkpointer.save(5, state, force=True)
  checkpointer.close()
  write_config(config, workdir)
  out = str(tmp_path / "m.jaxexport")
  assert export_cli.main(["--workdir", workdir, "--out", out, "--platforms", "cpu"]) == 0
  assert "m.jaxexport" in capsys.readouterr().out
  # The checkpoint's weights, in the function's argument order; not the optimizer's state.
  weights = jax.tree.leaves((state.params, state.frozen, state.batch_stats))
  stored = export_runtime.load(out)._weights
  assert len(stored) == len(weights)
  for got, want in zip(stored, weights):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  assert export_cli.main(["--workdir", workdir, "--out", out, "--platforms", "gpu9"]) == 2


def test_the_command_line_lists_the_exporters_platforms():
  assert export_cli.PLATFORMS == export.PLATFORMS  # repeated so --help imports no JAX
