"""Tests of sphere_jax/eval/manifest.py and of `evaluate.py --results` reading it: a result
folder cut short or mixed with another run's pickles is never scored as complete."""

import os
import pickle
import warnings

import pytest

from sphere_jax.cli import evaluate
from sphere_jax.eval import manifest


def _pickles(folder, names):
  for name in names:
    os.makedirs(os.path.dirname(os.path.join(folder, name)) or folder, exist_ok=True)
    with open(os.path.join(folder, name), "wb") as f:
      pickle.dump({}, f)


def test_a_finished_folder_checks_clean_and_every_mismatch_is_named(tmp_path):
  folder = str(tmp_path / "r")
  names = [f"results_{i:04d}.pkl" for i in range(4)] + ["scene1/000000.pkl"]
  record = manifest.start(folder, 5, writer="evaluate.py")
  _pickles(folder, names[:3])
  assert manifest.check_folder(folder).problems == [
    "the evaluate.py run that writes it did not finish: 3 of the 5 result files it planned are "
    "there (cut short by a kill or a full disk, or still running?)"
  ]
  _pickles(folder, names[3:])
  manifest.finish(folder, record, names)
  assert manifest.check_folder(folder).problems == []
  assert manifest.read(folder)["planned"] == 5 and "finished" in manifest.read(folder)
  os.remove(os.path.join(folder, "results_0001.pkl"))
  _pickles(folder, ["results_0040.pkl", "results_0041.pkl"])  # a longer earlier run's
  assert manifest.check_folder(folder).problems == [
    "1 of the 5 result files its manifest.json lists are missing (first: results_0001.pkl)",
    "it holds 2 result files its manifest.json does not list (first: results_0040.pkl; left by "
    "another run?)",
  ]
  assert manifest.remove_stale(folder) == 6 and manifest.result_files(folder) == []


def test_predict_runs_into_one_folder_merge_their_lists(tmp_path):
  folder = str(tmp_path / "p")
  first = manifest.start(folder, 1, writer="predict.py", merge=True)
  _pickles(folder, ["results_a.pkl"])
  manifest.finish(folder, first, ["results_a.pkl"])
  second = manifest.start(folder, 1, writer="predict.py", merge=True)
  assert second["planned"] == 2 and not second["complete"]
  _pickles(folder, ["results_b.pkl"])
  manifest.finish(folder, second, ["results_b.pkl"])
  check = manifest.check_folder(folder)
  assert check.problems == [] and check.manifest["files"] == ["results_a.pkl", "results_b.pkl"]


def test_evaluate_results_refuses_an_incomplete_folder_unless_told(tmp_path):
  folder = str(tmp_path / "r")
  manifest.start(folder, 40, writer="evaluate.py")  # 12 of 40 written, then a kill -9
  _pickles(folder, [f"results_{i:04d}.pkl" for i in range(12)])
  with pytest.raises(ValueError, match=r"did not finish: 12 of the 40 result files .*pass "
                     r"--ignore_manifest to score the folder as it is"):  # fmt: skip
    evaluate.check_results_folder(folder, ignore_manifest=False)
  with pytest.warns(UserWarning, match=r"did not finish: 12 of the 40 .*; scored as it is"):
    evaluate.check_results_folder(folder, ignore_manifest=True)
  os.remove(os.path.join(folder, manifest.MANIFEST))  # another method's folder
  with pytest.warns(UserWarning, match=r"has no manifest\.json: whether it holds every image"):
    evaluate.check_results_folder(folder, ignore_manifest=False)
  record = manifest.start(folder, 12, writer="evaluate.py")
  manifest.finish(folder, record, manifest.result_files(folder))
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    evaluate.check_results_folder(folder, ignore_manifest=False)


def test_a_manifest_that_does_not_read_is_named(tmp_path):
  folder = str(tmp_path / "r")
  _pickles(folder, ["results_0000.pkl"])
  for text in ("[1, 2]", "{cut short"):  # JSON, but not an object; not JSON
    with open(os.path.join(folder, manifest.MANIFEST), "w") as f:
      f.write(text)
    assert manifest.read(folder) is None
    where = os.path.join(folder, manifest.MANIFEST)
    assert manifest.check_folder(folder).problems == [f"{where} does not read as a manifest"]
