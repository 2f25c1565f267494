"""The command lines: one --help convention for every tool, train.py's workdir guard and config
check, evaluate.py, the synthetic generator's defaults."""

import inspect
import json
import os
import pickle
import re
import subprocess
import sys

import numpy as np
import train_worker
from absl import flags

from sphere_jax.cli import TOOLS
from sphere_jax.config import NOCS_CATEGORIES

HEADLINE = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")


def _python(*args, cwd, timeout=300):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  return subprocess.run(
    [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
  )


# Every command a user runs; a flag column 34 wide, then the help text (sphere_jax.command_line).
COMMANDS = [
  ["train.py"],
  ["evaluate.py"],
  ["predict.py"],
  *(["-m", f"sphere_jax.cli.{tool}"] for tool in TOOLS),
  ["-m", "sphere_jax.config"],
  ["benchmarks/bench.py"],
  ["benchmarks/bench_inference.py"],
  ["benchmarks/bench_pipeline.py"],
  ["benchmarks/bench_synthetic.py"],
  ["benchmarks/profile_step.py"],
]
# Runs `python COMMAND --help` in this process (a script by path, a module by name), then says
# on stderr whether JAX was imported: --help must answer before JAX's 3-10 s import.
HELP_PROBE = """
import runpy, sys
args = sys.argv[1:]
target = args[1] if args[0] == "-m" else args[0]
sys.argv = [target, "--help"]
status = 0
try:
  if args[0] == "-m":
    runpy.run_module(target, run_name="__main__", alter_sys=True)
  else:
    runpy.run_path(target, run_name="__main__")
except SystemExit as e:
  status = e.code or 0
print("jax imported:", "jax" in sys.modules, file=sys.stderr)
sys.exit(status)
"""
_FLAG_LINE = re.compile(r"^  (--\S+)(.*)$")


def _help_faults(text: str) -> list[str]:
  """What is wrong with a --help text: too long, no usage line, a flag without help."""
  lines = text.rstrip("\n").splitlines()
  faults = [] if len(lines) <= 25 else [f"{len(lines)} lines"]
  if len(lines) < 2 or not lines[1].startswith("usage: "):
    faults.append("no one-line description + usage line at the top")
  flag_lines = [i for i, line in enumerate(lines) if _FLAG_LINE.match(line)]
  if not flag_lines:
    faults.append("no flags listed")
  for i in flag_lines:
    name, text = _FLAG_LINE.match(lines[i]).groups()
    following = lines[i + 1] if i + 1 < len(lines) else ""
    if not text.strip() and following.startswith(" " * 34):  # a long name: help on the next line
      text = following
    if not text.strip():
      faults.append(f"{name} has no help text")
  return faults


def test_help_faults_catches_what_it_should():
  good = "Does X.\nusage: x --a=1\n\nflags:\n  --a=1" + " " * 27 + "the a\n"
  assert _help_faults(good) == []
  assert _help_faults(good + "  --b\n") == ["--b has no help text"]
  assert _help_faults("X\n" * 30)[0] == "30 lines"
  assert "no one-line description + usage line at the top" in _help_faults("long docstring\n")


def test_every_command_has_a_short_help_with_every_flag_explained_and_no_jax_import():
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  faults = {}
  for command in COMMANDS:
    if command[0].endswith(".py") and not os.path.exists(
      os.path.join(train_worker.REPO_ROOT, command[0])
    ):
      faults[command[0]] = ["missing"]
      continue
    done = subprocess.run([sys.executable, "-c", HELP_PROBE, *command], cwd=train_worker.REPO_ROOT,
                          env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    problems = [] if done.returncode == 0 else [f"exit status {done.returncode}: {done.stderr}"]
    problems += _help_faults(done.stdout)
    if done.stderr.splitlines()[-1:] != ["jax imported: False"]:
      problems.append(f"--help imported JAX (or said nothing of it): {done.stderr[-300:]}")
    if problems:
      faults[" ".join(command)] = problems
  assert faults == {}


def test_a_bad_flag_value_is_one_line_naming_the_flag(tmp_path):
  done = _python("-m", "sphere_jax.cli.synthetic", "--out", str(tmp_path / "d"),
                 "--difficulty=easy", cwd=train_worker.REPO_ROOT, timeout=120)  # fmt: skip
  assert done.returncode == 2 and done.stdout == ""
  assert done.stderr.strip().splitlines() == [
    "error: flag --difficulty=easy: value should be one of <standard|hard> (see --help)"
  ]
  assert not os.path.exists(tmp_path / "d")
  # The old argparse spelling is refused by name, not taken for something else.
  done = _python("-m", "sphere_jax.cli.synthetic", "--out", str(tmp_path / "d"),
                 "--train-models", "1", cwd=train_worker.REPO_ROOT, timeout=120)  # fmt: skip
  assert done.returncode == 2
  assert done.stderr.strip() == (
    "error: Unknown command line flag 'train-models'. Did you mean: train_models ? (see --help)"
  )
  # A misspelt override of train.py's default config (parsed as the flag is defined).
  done = _python("train.py", "--config.model.widht=3", cwd=train_worker.REPO_ROOT, timeout=120)
  assert done.returncode == 2 and done.stderr.strip().splitlines() == [
    "error: a --config override names no config field: 'widht' Did you mean \"width\" instead "
    'of "widht"? (see --help)'
  ]


def test_a_bad_config_arg_or_a_config_file_for_a_workdir_is_one_line(tmp_path):
  # get_config(arg) refusing its arg: config_flags wraps that in a traceback of its own.
  for spec, message in (
    ("synthetic:size=tinyy", "size='tinyy': expected one of tiny|quick"),
    ("configs/synthetic.py:lossx=l2", "unknown name 'lossx'"),
  ):
    done = _python("train.py", "--config", spec, cwd=train_worker.REPO_ROOT, timeout=120)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and message in lines[0], done.stderr
    assert lines[0].startswith("error: --config: config arg ") and "Traceback" not in lines[0]
  # A tool that reads a workdir takes overrides of its config.json, never a second config.
  done = _python("evaluate.py", "--workdir", str(tmp_path), "--config", "configs/synthetic.py",
                 cwd=train_worker.REPO_ROOT, timeout=120)  # fmt: skip
  assert done.returncode == 2 and done.stderr.strip().splitlines() == [
    "error: --config: this command reads the workdir's config.json (the run's whole config); "
    "override one of its fields with --config.a.b=V (see --help)"
  ]


def test_the_helps_say_what_the_tools_write():
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  texts = {
    tool: subprocess.run([sys.executable, f"{tool}.py", "--help"], cwd=train_worker.REPO_ROOT,
                         env=env, capture_output=True, text=True, timeout=120).stdout
    for tool in ("train", "predict", "evaluate")
  }  # fmt: skip
  assert "--config=synthetic" in texts["train"]  # the default config, by name
  for written in ("config.json", "checkpoints/", "metrics.jsonl", "TensorBoard"):
    assert written in texts["train"].splitlines()[0]
  for written in ("_poses.json", "results_<stem>.pkl", "_overlay.png"):
    assert written in texts["predict"]
  assert "--config.a.b=V" in texts["evaluate"] and "metrics.json" in texts["evaluate"]


def test_config_overrides_reach_a_module_tool_from_the_shell():
  from sphere_jax.config import load_config_file
  from sphere_jax.models import summary

  done = _python("-m", "sphere_jax.cli.summary", "--config", "configs/synthetic.py",
                 "--config.model.num_layers=0", "--config.model.width=32",
                 cwd=train_worker.REPO_ROOT, timeout=300)  # fmt: skip
  assert done.returncode == 0, done.stderr
  header, _, row = done.stdout.strip().splitlines()
  names = [c.strip() for c in header.strip("|").split("|")]
  values = dict(zip(names, (c.strip() for c in row.strip("|").split("|"))))
  config = load_config_file("configs/synthetic.py")
  config.model.width = 32
  ((_, want),) = summary.table_rows(config.model, [0])
  assert values["L"] == "0" and values["paper total"] == "-"
  assert int(values["total"].replace(",", "")) == want["total"]


def test_synthetic_cli_defaults_make_the_default_configs_dataset():
  """`python -m sphere_jax.cli.synthetic --out data/synthetic` writes what `python train.py`
  generates and checks for (data.datasets compares num_train, num_test, seed, difficulty)."""
  from sphere_jax.cli import synthetic as synthetic_cli
  from sphere_jax.config import load_config_file
  from sphere_jax.synthetic import dataset

  syn = load_config_file(os.path.join(train_worker.REPO_ROOT, "configs", "synthetic.py"))
  syn = syn.data.synthetic
  fv = flags.FlagValues()
  synthetic_cli.define_flags(fv)
  fv(["synthetic", "--out=x"])
  assert (fv.train, fv.test, fv.seed) == (syn.num_train, syn.num_test, syn.seed)
  assert (fv.difficulty, fv.depth_noise) == (syn.difficulty, syn.depth_noise)
  # train.py's generation passes no model counts: the CLI's must be generate()'s own.
  defaults = inspect.signature(dataset.generate).parameters
  assert fv.train_models == defaults["train_models"].default
  assert fv.val_models == defaults["val_models"].default


def test_synthetic_cli_writes_plain_lines_into_redirected_output(tmp_path):
  """stdout and stderr to pipes (a log file, a Slurm job): one line per report, no carriage
  returns (the progress module draws its bar only on a terminal)."""
  done = _python("-m", "sphere_jax.cli.synthetic", "--out", str(tmp_path / "d"), "--train", "2",
                 "--test", "1", "--workers", "1", "--train_models", "1", "--val_models", "1",
                 cwd=train_worker.REPO_ROOT, timeout=120)  # fmt: skip
  assert done.returncode == 0, done.stderr
  assert "\r" not in done.stdout and "\r" not in done.stderr
  assert re.search(r"^synthetic 3/3: images/s [0-9.]+$", done.stdout, re.M), done.stdout
  assert done.stderr == ""


def test_train_refuses_a_workdir_with_checkpoints(tmp_path):
  workdir = tmp_path / "run"
  os.makedirs(workdir / "checkpoints" / "500")
  done = _python(os.path.join(train_worker.REPO_ROOT, "train.py"), "--workdir", str(workdir),
                 cwd=tmp_path)  # fmt: skip
  assert done.returncode != 0
  assert "already holds checkpoints: pass --resume" in done.stderr.strip().splitlines()[-2]
  # It stopped before doing anything: no dataset generated, nothing written to the workdir.
  assert not os.path.exists(tmp_path / "data")
  assert sorted(os.listdir(workdir)) == ["checkpoints"]


def test_a_bad_enum_fails_before_data_and_workdir_in_two_quiet_lines(tmp_path):
  workdir = tmp_path / "run"
  done = _python(os.path.join(train_worker.REPO_ROOT, "train.py"), "--workdir", str(workdir),
                 "--config.model.attention=flash", cwd=tmp_path, timeout=120)  # fmt: skip
  assert done.returncode == 1
  assert done.stderr.strip().splitlines() == [
    "error: bad config: model.attention='flash': expected one of softmax|chunked|linear",
    "(the full traceback: --traceback or SPHERE_JAX_TRACEBACK=1)",
  ]
  assert done.stdout == ""
  assert not os.path.exists(workdir) and not os.path.exists(tmp_path / "data")


def test_evaluate_checks_the_workdir_config_before_loading(tmp_path):
  from sphere_jax.config import default_config

  workdir = tmp_path / "run"
  os.makedirs(workdir)
  saved = default_config().to_dict()
  saved["model"]["grid"] = "cube"
  with open(workdir / "config.json", "w") as f:
    json.dump(saved, f)
  done = _python(os.path.join(train_worker.REPO_ROOT, "evaluate.py"), "--workdir", str(workdir),
                 cwd=tmp_path, timeout=120)  # fmt: skip
  assert done.returncode == 1
  assert done.stderr.strip().splitlines()[0] == (  # the file at fault, then the field
    f"error: {workdir / 'config.json'}: model.grid='cube' is not registered (known: "
    "healpix|equirectangular|super_fibonacci); a fork registers it with @grids.register('cube') "
    "in a module of its own and lists that module in config.extensions (CONTRIBUTING.md, "
    "'Extending'), so that every command imports it before reading model.grid"
  )
  assert sorted(os.listdir(workdir)) == ["config.json"]


def _rotation_x(degrees: float) -> np.ndarray:
  a = np.radians(degrees)
  return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _rt(rotation, size, translation) -> np.ndarray:
  rt = np.eye(4)
  rt[:3, :3] = rotation * np.linalg.norm(size)
  rt[:3, 3] = translation
  return rt


def _write_results(folder):
  """Three images, every class; all poses exact except the camera's and the laptop's."""
  rng = np.random.default_rng(0)
  os.makedirs(folder)
  class_ids = (0, 1, 2, 3, 4, 5, 0, 3, 5)
  for i in range(3):
    gt_ids, gt_rts, gt_scales, pred_rts = [], [], [], []
    for k, c in enumerate(class_ids[3 * i : 3 * i + 3]):
      q, r = np.linalg.qr(rng.normal(size=(3, 3)))
      q = q * np.sign(np.diag(r))
      q *= np.sign(np.linalg.det(q))
      size = rng.uniform(0.05, 0.3, 3)
      t = np.array([0.3 * (k - 1), 0.1 * i, 0.8 + 0.4 * k])
      gt_ids.append(c + 1)
      gt_rts.append(_rt(q, size, t))
      gt_scales.append(size / np.linalg.norm(size))
      name = NOCS_CATEGORIES[c]
      # camera: 7 deg off (inside 10, outside 5); laptop: 3 cm off (inside 5, outside 2).
      rot = q @ _rotation_x(7.0) if name == "camera" else q
      shift = np.array([0.03, 0, 0]) if name == "laptop" else 0
      pred_rts.append(_rt(rot, size, t + shift))
    result = {
      "image_path": f"camera/val/00000/{i:04d}",
      "gt_class_ids": np.array(gt_ids, np.int32),
      "gt_bboxes": np.zeros((len(gt_ids), 4), np.int32),
      "gt_RTs": np.array(gt_rts, np.float32),
      "gt_scales": np.array(gt_scales, np.float32),
      "gt_handle_visibility": np.ones(len(gt_ids), np.int32),
      "pred_class_ids": np.array(gt_ids, np.int32),
      "pred_bboxes": np.zeros((len(gt_ids), 4), np.int32),
      "pred_scores": np.ones(len(gt_ids), np.float32),
      "pred_RTs": np.array(pred_rts, np.float32),
      "pred_scales": np.array(gt_scales, np.float32),
    }
    with open(os.path.join(folder, f"results_val_00000_{i:04d}.pkl"), "wb") as f:
      pickle.dump(result, f)


def test_evaluate_warns_when_the_workdir_takes_no_events(tmp_path, monkeypatch, capsys):
  """A read-only workdir evaluated with --out elsewhere keeps its report: one warning line."""
  import errno

  from sphere_jax.cli import evaluate
  from sphere_jax.eval import report

  def read_only(metrics, logdir, *args, **kwargs):
    raise OSError(errno.EROFS, os.strerror(errno.EROFS), logdir)

  monkeypatch.setattr(report, "write_tensorboard", read_only)
  evaluate._write_tensorboard("/ro/run", str(tmp_path / "eval"), 8, None, None, None)
  assert capsys.readouterr().out == (
    "warning: TensorBoard events not written into /ro/run: "
    "[Errno 30] Read-only file system: '/ro/run'\n"
  )
  evaluate._write_tensorboard("/ro/run", str(tmp_path / "eval"), 8, None, None, 2)
  assert "not written (--max_images" in capsys.readouterr().out


def test_evaluate_results_folder_writes_metrics_json(tmp_path):
  results = tmp_path / "results"
  _write_results(str(results))
  out = tmp_path / "report" / "metrics.json"  # --out is the report folder, created if needed
  done = _python(os.path.join(train_worker.REPO_ROOT, "evaluate.py"), "--results", str(results),
                 "--out", str(out.parent), cwd=tmp_path)  # fmt: skip
  assert done.returncode == 0, done.stderr[-4000:]
  assert os.path.isfile(out.parent / "table.md")
  with open(out) as f:
    metrics = json.load(f)["metrics"]
  classes = (*NOCS_CATEGORIES, "mean")
  for name in HEADLINE:
    assert set(metrics[name]) == set(classes), name
  want = {name: {c: 100.0 for c in NOCS_CATEGORIES} for name in HEADLINE}
  for name in ("5deg2cm", "5deg5cm"):
    want[name]["camera"] = 0.0
  for name in ("5deg2cm", "10deg2cm"):
    want[name]["laptop"] = 0.0
  for name in HEADLINE:
    for c in NOCS_CATEGORIES:
      if name == "IoU75" and c in ("camera", "laptop"):
        continue  # the slightly wrong boxes' IoU is not pinned down here
      np.testing.assert_allclose(metrics[name][c], want[name][c], atol=1e-6, err_msg=f"{name} {c}")
    if name != "IoU75":
      np.testing.assert_allclose(metrics[name]["mean"], np.mean(list(want[name].values())),
                                 atol=1e-6, err_msg=name)  # fmt: skip


def test_the_library_modules_of_moved_tools_name_their_command():
  """`python -m` on a module whose tool moved to sphere_jax/cli/ (it ran as a tool before): one
  error line naming the command, not a silent exit 0."""
  for module, tool in (("models.summary", "summary"), ("models.dinov2_check", "dinov2_check"),
                       ("data.prepare", "prepare")):  # fmt: skip
    done = subprocess.run([sys.executable, "-m", f"sphere_jax.{module}"], capture_output=True,
                          text=True, cwd=train_worker.REPO_ROOT, timeout=120)  # fmt: skip
    assert done.returncode == 1, (module, done.stderr)
    assert done.stderr.strip().splitlines() == [
      f"error: this module is the library of `python -m sphere_jax.cli.{tool}` (or `sphere-jax "
      f"{tool}`): run that"
    ]
