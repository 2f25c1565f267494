"""Tests of the study harness (sphere_jax.study): plan, resume decisions, aggregation, kill -9.

Oracles: NumPy statistics over hand-written metrics.json files, a fake `python` that records
which subprocesses the study launches, and a real tiny study killed with SIGKILL mid-way.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import train_worker

from sphere_jax import losses
from sphere_jax.config import NOCS_CATEGORIES
from sphere_jax.study import execute, plan, table

CLASSES = (*NOCS_CATEGORIES, "mean")


def _base_file(tmp_path, body="  c.train.num_steps = 10\n"):
  path = tmp_path / "base.py"
  path.write_text(
    "from sphere_jax.config import default_config\n\n\ndef get_config():\n"
    f"  c = default_config()\n{body}  return c\n"
  )
  return str(path)


def test_values_split_outside_brackets_and_aliases_resolve(tmp_path):
  assert plan.split_values("l1,l2, hyperbolic_l2") == ["l1", "l2", "hyperbolic_l2"]
  assert plan.split_values("(20,20),(28,28)") == ["(20,20)", "(28,28)"]
  with pytest.raises(ValueError, match="empty value"):
    plan.split_values("l1,,l2")
  _, config = plan.make_plan(_base_file(tmp_path), [], [], [1], False)
  for alias, key in (("backbone", "model.point_backbone"), ("layers", "model.num_layers")):
    assert plan.resolve_key(alias, config, "x") == key
  runs = plan.build_runs(config, ["model.equirect_shape=(20,20),(28,28)"], [1], False)
  assert [r.variant for r in runs] == [
    "model.equirect_shape=_20,20_",
    "model.equirect_shape=_28,28_",
  ]
  assert runs[0].overrides[0].flag() == "--config.model.equirect_shape=(20,20)"


def test_grid_and_one_at_a_time_rows(tmp_path):
  _, config = plan.make_plan(_base_file(tmp_path), [], [], [1], False)
  vary = ["loss=l1,hyperbolic_l2", "rgb=true,false"]
  grid = plan.build_runs(config, vary, [1, 2], one_at_a_time=False)
  assert [r.name for r in grid] == [
    f"loss.name={loss}+model.use_rgb={rgb}/seed{s}"
    for loss in ("l1", "hyperbolic_l2")
    for rgb in ("true", "false")
    for s in (1, 2)
  ]
  rows = plan.build_runs(config, vary, [1], one_at_a_time=True)
  # hyperbolic_l2 and use_rgb=true are the base's own values: they are the base row.
  assert [r.name for r in rows] == ["base/seed1", "loss.name=l1/seed1", "model.use_rgb=false/seed1"]
  assert rows[2].overrides == (plan.Override("model.use_rgb", "false"),)


@pytest.mark.parametrize(
  "vary, match",
  [
    ("lyers=1,2", "no config field 'lyers'"),
    ("model=1", "config section"),
    ("layers=two", "'two' is not a int"),
    ("rgb=maybe", "'maybe' is not a bool"),
    ("loss=l3", "unknown loss 'l3'"),
    ("seed=1,2", "set by the study itself"),
    ("layers", "expected KEY=VALUE"),
  ],
)
def test_bad_vary_names_the_argument(tmp_path, vary, match):
  with pytest.raises(ValueError, match=match) as err:
    plan.make_plan(_base_file(tmp_path), [], [vary], [1], False)
  assert f"--vary {vary}" in str(err.value)


def test_a_registered_fork_loss_can_be_varied(tmp_path):
  name = "test_study_fork_loss"
  with pytest.raises(ValueError, match="unknown loss"):
    plan.make_plan(_base_file(tmp_path), [], [f"loss=l1,{name}"], [1], False)
  losses.register(name)(lambda pred, target: ((pred - target) ** 2).sum(-1).mean())
  try:
    new_plan, _ = plan.make_plan(_base_file(tmp_path), [], [f"loss=l1,{name}"], [1], False)
  finally:
    del losses._REGISTRY[name]
  assert [r["variant"] for r in new_plan["runs"]] == ["loss.name=l1", f"loss.name={name}"]


def test_another_plan_is_refused_unless_extended(tmp_path):
  out, base = str(tmp_path / "study"), _base_file(tmp_path)
  first, _ = plan.make_plan(base, ["steps=5"], ["loss=l1,l2"], [1], False)
  plan.write_plan(out, first)
  assert plan.reconcile(out, first, extend=False) == first  # same arguments: resume
  more, _ = plan.make_plan(base, ["steps=5"], ["loss=l1,l2,smooth_l1"], [1, 2], False)
  with pytest.raises(ValueError, match="--extend"):
    plan.reconcile(out, more, extend=False)
  merged = plan.reconcile(out, more, extend=True)
  names = [r["name"] for r in merged["runs"]]
  assert names[:2] == [r["name"] for r in first["runs"]] and len(names) == 6
  assert len(set(names)) == 6
  plan.write_plan(out, merged)
  assert plan.reconcile(out, first, extend=False) == merged  # the first command resumes all
  other_sets, _ = plan.make_plan(base, ["steps=6"], ["loss=l1,l2"], [1], False)
  with pytest.raises(ValueError, match="another sets"):
    plan.reconcile(out, other_sets, extend=True)
  edited = _base_file(tmp_path, body="  c.train.num_steps = 11\n")  # same path, new bytes
  changed, _ = plan.make_plan(edited, ["steps=5"], ["loss=l1,l2"], [1], False)
  with pytest.raises(ValueError, match="another base_sha256"):
    plan.reconcile(out, changed, extend=True)


def _write_run(workdir, per_class: dict, angle: float | None, walls: list[float | None]):
  os.makedirs(os.path.join(workdir, "eval"), exist_ok=True)
  metrics = {"metrics": per_class, "counts": {}}
  with open(os.path.join(workdir, "eval", "metrics.json"), "w") as f:
    json.dump(metrics, f)
  if angle is not None:
    with open(os.path.join(workdir, "eval", "nocs_errors.md"), "w") as f:
      f.write("| Method | Angle (deg) | Distance (x100) |\n|---|:-:|:-:|\n")
      f.write(
        f"| DPDN (paper) | 16.62 | 10.50 |\n| sphere-jax (synthetic) | {angle:.2f} | 30.00 |\n"
      )
  attempts = [{"phase": "train", "wall_s": w, "rc": None if w is None else 0} for w in walls]
  with open(os.path.join(workdir, execute.RUN_RECORD), "w") as f:
    json.dump({"attempts": attempts}, f)


def test_aggregation_matches_numpy(tmp_path):
  out = str(tmp_path / "study")
  rng = np.random.default_rng(0)
  runs = [
    plan.RunSpec(v, (plan.Override("loss.name", v),), s) for v in ("l1", "l2") for s in (1, 2, 3)
  ]
  written = {}
  for run in runs:
    per_class = {
      m: {c: float(rng.uniform(0, 100)) for c in CLASSES} for m in ("5deg2cm", "10deg5cm", "IoU75")
    }
    if run.name == "l2/seed2":
      per_class["5deg2cm"]["camera"] = None  # a class without GT: NaN in the evaluator
    angle = float(rng.uniform(5, 60))
    walls = [60.0 * run.seed, None] if run.name == "l1/seed3" else [30.0, 12.0 * run.seed]
    _write_run(os.path.join(out, run.name), per_class, angle, walls)
    written[run.name] = (per_class, round(angle, 2), sum(w for w in walls if w is not None))
  result = table.aggregate(out, runs, [execute.DEFAULT_SPLIT])["splits"]["test"]
  assert list(result) == ["l1", "l2"]  # variants in plan order
  for variant in ("l1", "l2"):
    seeds = [f"{variant}/seed{s}" for s in (1, 2, 3)]
    for metric in ("5deg2cm", "10deg5cm", "IoU75"):
      for c in CLASSES:
        x = np.array(
          [written[n][0][metric][c] for n in seeds if written[n][0][metric][c] is not None]
        )
        got = result[variant]["metrics"][metric][c]
        assert got["n"] == len(x)
        np.testing.assert_allclose(
          [got["mean"], got["std"], got["min"], got["max"]],
          [x.mean(), x.std(ddof=1), x.min(), x.max()],
          rtol=1e-12,
        )
    angles = np.array([written[n][1] for n in seeds])
    np.testing.assert_allclose(
      result[variant]["metrics"]["nocs_angle_deg"]["mean"]["mean"], angles.mean()
    )
    walls = np.array([written[n][2] for n in seeds]) / 60
    np.testing.assert_allclose(
      result[variant]["metrics"]["wall_min"]["mean"]["std"], walls.std(ddof=1)
    )
  assert result["l2"]["metrics"]["5deg2cm"]["camera"]["n"] == 2
  assert result["l1"]["interrupted_attempts"] == 1 and result["l2"]["interrupted_attempts"] == 0
  # One seed: no std; a missing run: counted as not evaluated.
  single = table.aggregate(
    out, runs[:1] + [plan.RunSpec("l1", runs[0].overrides, 9)], [execute.DEFAULT_SPLIT]
  )
  row = single["splits"]["test"]["l1"]
  assert row["evaluated_seeds"] == [1] and row["seeds"] == [1, 9]
  assert row["metrics"]["IoU75"]["mean"]["std"] is None
  assert row["metrics"]["IoU75"]["mean"]["mean"] == written["l1/seed1"][0]["IoU75"]["mean"]


def test_tables_and_plot_are_written(tmp_path):
  out = str(tmp_path / "study")
  study, _ = plan.make_plan(_base_file(tmp_path), [], ["loss=l1,l2"], [1, 2], False)
  for i, run in enumerate(plan.runs_of(study)):
    per_class = {m: {c: 10.0 * i + 1 for c in CLASSES} for m in ("5deg2cm", "10deg5cm", "IoU75")}
    _write_run(os.path.join(out, run.name), per_class, 20.0 + i, [120.0])
  table.write_tables(out, study, [execute.DEFAULT_SPLIT])
  md = open(os.path.join(out, "table.md")).read()
  # loss.name=l2: seeds 1 and 2 are runs 2 and 3 -> 21 and 31: mean 26, std 7.07, min-max.
  assert "| `loss.name=l2` | 2/2 | 26.0 ± 7.1 (21.0–31.0) |" in md
  assert "### test: IoU75 per category" in md
  assert os.path.getsize(os.path.join(out, "study.png")) > 5000
  assert json.load(open(os.path.join(out, "table.json")))["splits"]["test"]["loss.name=l1"]


def test_study_png_labels_its_axes_and_marks_failed_and_missing_runs(tmp_path):
  out = str(tmp_path / "study")
  study, _ = plan.make_plan(_base_file(tmp_path), [], ["loss=l1,l2,smooth_l1"], [1, 2], False)
  per_class = {m: {c: 50.0 for c in CLASSES} for m in ("5deg2cm", "10deg5cm", "IoU75")}
  names = {}
  for run in plan.runs_of(study):
    names.setdefault(run.variant, []).append(run.name)
  (l1, l2, smooth) = names.values()
  for name in (*l1, l2[0]):
    _write_run(os.path.join(out, name), per_class, 20.0, [60.0])
  # l2's seed 2 failed (train.py exited 1, no metrics); smooth_l1 has not run at all.
  os.makedirs(os.path.join(out, l2[1]))
  with open(os.path.join(out, l2[1], execute.RUN_RECORD), "w") as f:
    json.dump({"attempts": [{"phase": "train", "wall_s": 3.0, "rc": 1}]}, f)
  result = table.aggregate(out, plan.runs_of(study), [execute.DEFAULT_SPLIT])
  rows = result["splits"]["test"]
  assert [rows[v]["failed_seeds"] for v in rows] == [[], [2], []]
  assert "| `loss.name=l2` | 1/2 (1 failed) |" in table.markdown(result, study)

  fig = table.figure(result)
  axes = [ax for ax in fig.axes if ax.get_title()]
  assert [ax.get_ylabel() for ax in axes] == ["class-mean AP (%)"] * 3 + [
    "mean NOCS angle error (degrees)", "wall time (minutes)",
  ]  # fmt: skip
  for ax in axes:
    marks = {}
    for line in ax.get_lines():
      if line.get_label() in (table.FAILED_LABEL, table.PENDING_LABEL):
        marks.setdefault(line.get_label(), []).extend(line.get_xdata())
    # Variant 1 (l2): one red cross; variant 2 (smooth_l1): its two seeds, side by side.
    assert marks[table.FAILED_LABEL] == [1.0]
    assert sorted(marks[table.PENDING_LABEL]) == pytest.approx([1.91, 2.09])
    failed = [line for line in ax.get_lines() if line.get_label() == table.FAILED_LABEL][0]
    assert failed.get_marker() == "x" and failed.get_color() == "tab:red"
  (legend,) = fig.legends
  assert [t.get_text() for t in legend.get_texts()] == [
    table.BAR_LABEL, table.SEED_LABEL, table.FAILED_LABEL, table.PENDING_LABEL,
  ]  # fmt: skip


FAKE_PYTHON = """#!{python}
import json, os, sys
# The study runs the tools as `python -m sphere_jax.cli.train | evaluate`.
assert sys.argv[1] == "-m", sys.argv
tools = {{"sphere_jax.cli.train": "train.py", "sphere_jax.cli.evaluate": "evaluate.py"}}
script = tools[sys.argv[2]]
args = sys.argv[3:]
with open(os.environ["FAKE_LOG"], "a") as f:
  f.write(json.dumps([script, *args]) + "\\n")
workdir = args[args.index("--workdir") + 1]
if script == "train.py":
  steps = int(os.environ.get("FAKE_STEPS", "3"))
  with open(os.path.join(workdir, "config.json"), "w") as f:
    json.dump({{"train": {{"num_steps": steps}}}}, f)
  os.makedirs(os.path.join(workdir, "checkpoints", str(steps)), exist_ok=True)
else:
  rc = int(os.environ.get("FAKE_EVAL_RC", "0"))
  out = args[args.index("--out") + 1] if "--out" in args else os.path.join(workdir, "eval")
  if rc == 0:
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "metrics.json"), "w") as f:
      json.dump({{"metrics": {{}}}}, f)
  sys.exit(rc)
"""


def test_run_one_trains_resumes_and_skips_by_what_is_on_disk(tmp_path, monkeypatch):
  fake = tmp_path / "python"
  fake.write_text(FAKE_PYTHON.format(python=sys.executable))
  fake.chmod(0o755)
  log = tmp_path / "calls.jsonl"
  monkeypatch.setenv("FAKE_LOG", str(log))
  out = str(tmp_path / "study")
  spec = plan.RunSpec("loss.name=l2", (plan.Override("loss.name", "l2"),), 3)
  sets = (plan.Override("train.num_steps", "3"),)
  workdir = os.path.join(out, spec.name)
  lock = open(tmp_path / "lock", "w")

  def run():
    if log.exists():
      log.unlink()
    result = execute.run_one(
      out, "base.py", sets, spec, (execute.DEFAULT_SPLIT,), lock.fileno(), python=str(fake)
    )
    calls = [json.loads(line)[0] for line in log.read_text().splitlines()] if log.exists() else []
    return result.status, calls

  assert run() == ("ran", ["train.py", "evaluate.py"])
  record = json.load(open(os.path.join(workdir, execute.RUN_RECORD)))
  assert [a["phase"] for a in record["attempts"]] == ["train", "eval:test"]
  assert all(a["rc"] == 0 and a["wall_s"] >= 0 for a in record["attempts"])
  assert run() == ("done", [])  # metrics.json there: nothing runs
  train_call = [a for a in record["attempts"] if a["phase"] == "train"][0]["command"]
  assert train_call[-3:] == [  # a fresh workdir: no --resume (it needs a config.json)
    "--config.train.num_steps=3",
    "--config.loss.name=l2",
    "--config.seed=3",
  ]
  with open(os.path.join(workdir, "eval", "metrics.json"), "w") as f:
    f.write('{"metrics": {')  # cut short by a kill
  assert run() == ("ran", ["evaluate.py"])  # trained: evaluate only
  record = json.load(open(os.path.join(workdir, execute.RUN_RECORD)))
  record["attempts"][-1].update(rc=None, wall_s=None)  # killed after metrics.json was written
  json.dump(record, open(os.path.join(workdir, execute.RUN_RECORD), "w"))
  assert run() == ("ran", ["evaluate.py"])
  os.remove(os.path.join(workdir, "eval", "metrics.json"))
  monkeypatch.setenv("FAKE_STEPS", "5")
  json.dump({"train": {"num_steps": 5}}, open(os.path.join(workdir, "config.json"), "w"))
  assert run() == ("ran", ["train.py", "evaluate.py"])  # checkpoint 3 of 5 steps: resume
  record = json.load(open(os.path.join(workdir, execute.RUN_RECORD)))
  assert [a for a in record["attempts"] if a["phase"] == "train"][-1]["command"][-1] == "--resume"
  os.remove(os.path.join(workdir, "eval", "metrics.json"))
  monkeypatch.setenv("FAKE_EVAL_RC", "1")
  status, calls = run()
  assert status == "failed" and calls == ["evaluate.py"]
  assert execute.wall_seconds(workdir)[1] == 1  # the attempt marked as killed above

  # A second test set: the run's config.json with the split's overrides, into eval_<name>/.
  monkeypatch.setenv("FAKE_EVAL_RC", "0")
  hard = execute.EvalSplit("hard", "eval_hard", (plan.Override("data.root", "data/hard"),))
  result = execute.run_one(
    out, "base.py", sets, spec, (execute.DEFAULT_SPLIT, hard), lock.fileno(), python=str(fake)
  )
  assert result.status == "ran"
  calls = [json.loads(line) for line in log.read_text().splitlines()][-2:]
  assert calls[0][:3] == ["evaluate.py", "--workdir", workdir] and "--config" not in calls[0]
  assert calls[1] == [  # the run's config.json with the split's overrides, no --config file
    "evaluate.py", "--workdir", workdir, "--overlays", "0", "--config.data.root=data/hard",
    "--out", os.path.join(workdir, "eval_hard"),
  ]  # fmt: skip
  assert execute.evaluated(workdir, hard)


def test_cli_refuses_new_eval_splits_without_extend(tmp_path, capsys):
  from sphere_jax.cli import study as cli

  out, base = str(tmp_path / "study"), _base_file(tmp_path)
  args = ["--config", base, "--out", out, "--vary", "loss=l1,l2", "--dry_run"]
  stored, _ = plan.make_plan(base, [], ["loss=l1,l2"], [1], False)
  plan.write_plan(out, stored | {"eval_splits": []})
  assert cli.main(args) == 0  # same plan: resumes
  assert "loss.name=l2/seed1 --config.loss.name=l2" in capsys.readouterr().out
  split = ["--eval_split", "hard:data.root=data/synthetic_hard;data.test_masks=mrcnn"]
  assert cli.main(args + split) == 2
  assert "--extend" in capsys.readouterr().err
  assert cli.main(args + split + ["--extend"]) == 0
  plan.write_plan(out, stored | {"eval_splits": [["hard", [["data.root", "x"]]]]})
  assert cli.main(args) == 0  # a stored split is kept: no --extend needed
  assert cli.main(args + ["--eval_split", "hard:data.rot=x"]) == 2
  assert "no config field 'data.rot'" in capsys.readouterr().err


def test_cli_config_overrides_become_the_fixed_overrides_of_every_run(tmp_path, capsys):
  from sphere_jax.cli import study as cli

  out, base = str(tmp_path / "study"), _base_file(tmp_path)
  args = ["--config", base, "--out", out, "--vary", "loss=l1,l2", "--seeds=2"]
  overrides = ["--config.train.num_steps=5", "--config.augment.color_jitter=(0.1,0.2,0.3,0.0)"]
  assert cli.main([*args, *overrides, "--dry_run"]) == 0
  lines = capsys.readouterr().out.strip().splitlines()
  assert lines == [f"loss.name={v}/seed{s} --config.loss.name={v}" for v in ("l1", "l2")
                   for s in (1, 2)]  # fmt: skip
  assert cli.main([*args, *overrides, "--table_only"]) == 0
  stored = json.load(open(os.path.join(out, "study.json")))
  assert stored["base"] == os.path.abspath(base)
  jitter = ["augment.color_jitter", "(0.1, 0.2, 0.3, 0.0)"]
  assert stored["sets"] == [["train.num_steps", "5"], jitter]
  # Each run's train.py gets them back as --config overrides, which parse to the same values.
  flags = [plan.Override(k, v).flag() for k, v in stored["sets"]]
  sets = [plan.Override(k, v) for k, v in stored["sets"]]
  config = plan.apply_overrides(plan.make_plan(base, [], [], [1], False)[1], sets)
  assert flags[0] == "--config.train.num_steps=5" and config.train.num_steps == 5
  assert config.augment.color_jitter == (0.1, 0.2, 0.3, 0.0)
  # Other overrides for the same folder: refused, naming what differs.
  capsys.readouterr()
  assert cli.main([*args, "--config.train.num_steps=6", "--dry_run"]) == 2
  assert "another sets" in capsys.readouterr().err
  # The old spelling is a one-line flag error, not a silently ignored argument.
  assert cli.main(["--base", base, "--out", out]) == 2
  assert capsys.readouterr().err.startswith("error: Unknown command line flag 'base'")


def _study(args, env, **kwargs):
  return [sys.executable, "-m", "sphere_jax.cli.study", *args], dict(
    env=env, cwd=train_worker.REPO_ROOT, **kwargs
  )


@pytest.mark.slow
def test_killed_study_resumes_without_redoing_finished_runs(tmp_path):
  root = train_worker.synthetic_root(str(tmp_path))
  config = train_worker.write_config_file(
    str(tmp_path / "tiny.py"), root, num_steps=2, checkpoint_every=2, log_every=1
  )
  out = str(tmp_path / "study")
  env = train_worker.subprocess_env(str(tmp_path / "cache"), num_devices=1)
  # Variants that compile the same programs, so the second run reuses the first's compile.
  args = ["--config", config, "--out", out, "--vary", "train.keep_checkpoints=2,3"]
  first, second = (os.path.join(out, f"train.keep_checkpoints={k}", "seed1") for k in (2, 3))
  cmd, kw = _study(args, env)
  with open(tmp_path / "study.log", "w") as log:
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, **kw)
    deadline = time.time() + 600
    # The second run's record appears once the first is finished and recorded.
    while not os.path.exists(os.path.join(second, execute.RUN_RECORD)):
      assert proc.poll() is None, (tmp_path / "study.log").read_text()[-3000:]
      assert time.time() < deadline
      time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
  assert execute.evaluated(first) and not execute.evaluated(second)
  metrics_file = execute.metrics_path(first)
  mtime = os.stat(metrics_file).st_mtime_ns
  record = open(os.path.join(first, execute.RUN_RECORD)).read()

  done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kw)
  assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
  assert f"{os.path.relpath(first, out)}: done" in done.stdout
  assert os.stat(metrics_file).st_mtime_ns == mtime
  assert open(os.path.join(first, execute.RUN_RECORD)).read() == record
  attempts = json.load(open(os.path.join(second, execute.RUN_RECORD)))["attempts"]
  assert attempts[0]["wall_s"] is None and attempts[-1]["rc"] == 0  # the killed one is recorded

  # The table follows the runs' own metrics.json files.
  with open(metrics_file) as f:
    metrics = json.load(f)
  metrics["metrics"]["5deg2cm"]["mean"] = 12.5
  with open(metrics_file, "w") as f:
    json.dump(metrics, f)
  done = subprocess.run(
    cmd[:] + ["--table_only"], capture_output=True, text=True, timeout=300, **kw
  )
  assert done.returncode == 0, done.stderr[-3000:]
  rows = json.load(open(os.path.join(out, "table.json")))["splits"]["test"]
  assert rows["train.keep_checkpoints=2"]["metrics"]["5deg2cm"]["mean"]["mean"] == 12.5
  with open(execute.metrics_path(second)) as f:
    want = json.load(f)["metrics"]["10deg5cm"]["bowl"]
  assert rows["train.keep_checkpoints=3"]["metrics"]["10deg5cm"]["bowl"]["values"]["1"] == want
  assert "| `train.keep_checkpoints=2` | 1/1 | 12.5 |" in open(os.path.join(out, "table.md")).read()
  # Another plan in the same folder is refused, naming --extend.
  refused = subprocess.run(
    cmd[:-1] + ["train.keep_checkpoints=2,3,4"], capture_output=True, text=True, **kw
  )
  assert refused.returncode == 2 and "--extend" in refused.stderr


def test_an_interrupted_study_lets_its_run_end_cleanly(monkeypatch):
  """SIGTERM of the study is passed on to its run at once (which then exits 143 after its own
  clean-up); after a Ctrl-C the run, which got it too, may end by itself, else it is passed on."""
  from sphere_jax import logs

  # SIGINT at its default, as a terminal's foreground job has it: a shell's background job
  # (`pytest ... &`) starts with SIGINT ignored, which its children inherit.
  child = (
    "import signal, sys, time\n"
    "signal.signal(signal.SIGINT, signal.SIG_DFL)\n"
    "signal.signal(signal.SIGTERM, lambda *a: sys.exit(143))\n"
    "print('ready', flush=True)\n"
    "time.sleep(60)\n"
  )
  for interrupt, status in ((logs.Terminated(), 143), (KeyboardInterrupt(), -signal.SIGINT)):
    monkeypatch.setattr(execute, "CTRL_C_GRACE_S", 0.2)
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "ready\n"
    start = time.monotonic()
    assert execute._stop_child(proc, interrupt) == status
    assert time.monotonic() - start < 30


def test_seeds_flag_is_a_count_or_a_list_of_distinct_seeds():
  from sphere_jax.cli.study import _seeds

  assert _seeds("3") == [1, 2, 3]
  assert _seeds("1,5,7") == [1, 5, 7]
  assert _seeds("2,") == [2]  # one seed that is not seed 1
  bad_values = (("x", "a count N"), ("1,1", "none twice"), ("0", "at least one"), (",", "at least"))
  for bad, match in bad_values:
    with pytest.raises(ValueError, match=match):
      _seeds(bad)
