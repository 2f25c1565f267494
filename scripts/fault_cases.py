"""The faults `scripts/fault_drill.py` replays, one method each, judged by its `Drill` harness.

Each case drives one fault a new user met through a public entry point and calls
`self.record(fault, outcome, handled_clearly, lost)`; the harness (`Drill`: the tiny trained
workdir `self.workdir`, `self.train` / `self.run` subprocess helpers, `self.copy`, the table)
lives in fault_drill.py.
"""

import hashlib
import json
import os
import pickle
import re
import shutil
import textwrap
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class FaultCases:
  """The drill's cases; mixed into `fault_drill.Drill`, which provides the helpers they call."""

  # -- 1: pickles ------------------------------------------------------------------------------
  def pickles(self, fault):
    from sphere_jax.data.formats import labels
    from sphere_jax.eval import results_io

    marker = self.marker

    class Payload:
      def __reduce__(self):
        return (os.system, (f"touch {marker}",))

    valid = _result_dict()
    clear, ran, count = True, False, 0
    for protocol in range(6):
      for obj in (Payload(), {**valid, "pred_scores": Payload()}):  # top level, nested
        folder = os.path.join(self.tmp, f"evil_results_{count}")
        os.makedirs(folder)
        path = os.path.join(folder, "results_val_00000_0000.pkl")
        with open(path, "wb") as f:
          pickle.dump(obj, f, protocol=protocol)
        count += 1
        try:
          results_io.load_results(folder)
          clear = False
        except Exception as e:
          clear &= path in str(e)
        ran |= self.payload_ran()
    # The command line, once: the file named in a short message.
    done = self.run(os.path.join(REPO, "evaluate.py"), "--results", folder, timeout=200)
    ran |= self.payload_ran()
    clear &= done.returncode != 0 and path in done.stderr and self.short(done)
    label = os.path.join(self.tmp, "evil_label.pkl")
    with open(label, "wb") as f:
      pickle.dump({"class_ids": Payload()}, f, protocol=2)
    try:
      labels.read_label(label)
      clear = False
    except Exception as e:
      clear &= label in str(e)
    ran |= self.payload_ran()
    self.record(fault, f"{count} result files (protocols 0-5, top level and nested) and a label "
                f"refused: {self.last(done)}", clear and not ran,
                "CODE RAN" if ran else "no")  # fmt: skip

  # -- 2, 3: resume ----------------------------------------------------------------------------
  def failed_resume(self, fault):
    workdir = self.copy("resume_width")
    before = _snapshot(workdir)
    done = self.train("--workdir", workdir, "--resume", "--config.model.width=48")
    changed = _snapshot(workdir) != before
    clear = done.returncode == 1 and "model.width: 32 -> 48" in done.stderr and self.short(done)
    self.record(fault, f"refused before any work: {self.last(done, 2)}", clear,
                "workdir files changed" if changed else "no")  # fmt: skip

  def resume_base(self, fault):
    workdir = self.copy("resume_base")
    done = self.train("--workdir", workdir, "--resume", "--config.train.keep_checkpoints=4")
    out = done.stdout
    clear = (done.returncode == 0 and "with its config.json" in out
             and "train.keep_checkpoints: 3 -> 4" in out)  # fmt: skip
    with open(os.path.join(workdir, "config.json")) as f:
      saved = json.load(f)
    kept = saved["model"]["width"] == 32 and saved["train"]["keep_checkpoints"] == 4
    diff = " ".join(line.strip() for line in out.splitlines() if "->" in line)
    self.record(fault, f"config.json is the base; printed diff: {diff}", clear and kept,
                "no" if kept else "config.json lost its values")  # fmt: skip

  # -- 4: damaged checkpoints ------------------------------------------------------------------
  def damaged_arrays(self, fault):
    workdir = self.copy("damaged")
    data = os.path.join(workdir, "checkpoints", "8", "state", "ocdbt.process_0", "d")
    for name in os.listdir(data):
      with open(os.path.join(data, name), "r+b") as f:
        f.truncate(100)
    bad = os.path.join(workdir, "checkpoints", "8")
    ev = self.run(os.path.join(REPO, "evaluate.py"), "--workdir", workdir, "--max_images", "1",
                  "--overlays", "0", "--out", os.path.join(self.tmp, "damaged_eval"))  # fmt: skip
    fell_back = ev.returncode == 0 and f"checkpoint {bad} is damaged" in ev.stderr
    step = self.run(os.path.join(REPO, "evaluate.py"), "--workdir", workdir, "--step", "8",
                    "--max_images", "1", "--overlays", "0")  # fmt: skip
    named = step.returncode == 1 and "Error reading" in step.stderr and self.short(step)
    res = self.train("--workdir", workdir, "--resume")
    resumed = res.returncode == 0 and "resumed from" in res.stdout and "(step 4)" in res.stdout
    kept = os.path.isdir(os.path.join(workdir, "damaged_checkpoints", "8"))
    checks = {"evaluate fell back": fell_back and self.short(ev), "--step 8 named": named,
              "resume fell back": resumed and self.short(res)}  # fmt: skip
    failed = [k for k, ok in checks.items() if not ok]
    self.record(
      fault,
      (f"FAILED: {failed}; " if failed else "")
      + f"evaluate and resume fell back to checkpoint 4 (warning names {bad}); --step 8: "
      f"{self.last(step, 6 if failed else 1)[:900 if failed else 160]}",
      not failed,
      "no" if kept else "the damaged checkpoint is gone",
    )

  def damaged_metadata(self, fault):
    workdir = self.copy("damaged_meta")
    metadata = os.path.join(workdir, "checkpoints", "8", "state", "_METADATA")
    with open(metadata, "r+b") as f:
      f.truncate(50)
    done = self.run(os.path.join(REPO, "evaluate.py"), "--workdir", workdir, "--step", "8",
                    "--max_images", "1", "--overlays", "0")  # fmt: skip
    clear = (done.returncode == 1 and metadata in done.stderr
             and "does not match" not in done.stderr and self.short(done))  # fmt: skip
    self.record(fault, self.last(done), clear, "no" if os.path.exists(metadata) else "deleted")

  # -- 5: noise, full and read-only disks ------------------------------------------------------
  def full_disk(self, fault):
    workdir = os.path.join(self.tmp, "full_disk")
    done = self.train("--config", self.config, "--workdir", workdir,
                      "--config.train.checkpoint_every=1", "--config.data.num_workers=2",
                      runner="fail_writes")  # fmt: skip
    want = f"error: writing checkpoint {workdir}/checkpoints/1 failed: [Errno 28]"
    clear = (done.returncode == 1 and self.last(done).startswith(want)
             and "curves.png" not in done.stderr and self.short(done, 4))  # fmt: skip
    self.record(fault, f"{len(message_lines(done.stderr))} lines on stderr, last: "
                f"{self.last(done)}", clear)  # fmt: skip

  def quiet_logs(self, fault):
    text = self.train_output.stdout + self.train_output.stderr
    info = [line for line in text.splitlines() if line[:1] == "I" and line[1:5].isdigit()]
    noise = [n for n in ("Unable to initialize backend", "leaked shared_memory") if n in text]
    self.record(fault, f"a whole training run printed {len(info)} INFO lines, noise: {noise}",
                not info and not noise)  # fmt: skip

  # -- 6: record shards ------------------------------------------------------------------------
  def records(self, fault):
    out = os.path.join(self.tmp, "shards")
    build = self.run("-m", "sphere_jax.cli.build_records", "--config", self.config, "--out", out)
    recipe = build.returncode == 0 and os.path.isfile(os.path.join(out, "records_info.json"))
    check = [
      "-c",
      textwrap.dedent(f"""
        from sphere_jax.config import load_config_file
        from sphere_jax.data import datasets
        c = load_config_file({self.config!r}); c.data.records = {out!r}
        datasets.prepare(c); (s,), _ = datasets.train_sources(c); print("records", len(s))
      """),
    ]
    used = self.run(*check)
    label = os.path.join(self.root, "camera", "train", "00000", "0000_label.pkl")
    st = os.stat(label)
    os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a "fixed" label
    stale = self.train("--config", self.config, "--workdir", os.path.join(self.tmp, "stale"),
                       f"--config.data.records={out}")  # fmt: skip
    os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns))
    stopped = stale.returncode == 1 and "label/list files changed" in stale.stderr
    self.record(
      fault,
      f"README recipe {'works' if recipe and 'records' in used.stdout else 'FAILS'}; after a "
      f"label changed: {self.last(stale, 3)[:200]}",
      recipe and used.returncode == 0 and stopped and self.short(stale),
    )

  # -- 7, 8, 9: Predictor, RANSAC, readers -----------------------------------------------------
  def predictor(self, fault):
    from sphere_jax.inference import Predictor

    predictor = Predictor.from_checkpoint(self.workdir)
    h, w = 60, 80
    rgb = np.zeros((h, w, 3), np.uint8)
    depth = np.full((h, w), 0.6, np.float32)
    mask = np.zeros((1, h, w), bool)
    mask[0, 20:40, 30:50] = True
    k = (500.0, 500.0, 40.0, 30.0)
    inf_depth = depth.copy()
    inf_depth[20:25, 30:50] = np.inf
    cases = {
      "uint16 mm depth": lambda: predictor.predict(rgb, (depth * 1000).astype(np.uint16), k,
                                                   mask, [0]),  # fmt: skip
      "inf depth": lambda: predictor.predict(rgb, inf_depth, k, mask, [0]),
      "zero intrinsics": lambda: predictor.predict(rgb, depth, (0, 0, 40, 30), mask, [0]),
      "NaN intrinsics": lambda: predictor.predict(rgb, depth, (np.nan,) * 4, mask, [0]),
      "short class_ids": lambda: predictor.predict(rgb, depth, k, np.repeat(mask, 2, 0), [0]),
      "2-D mask": lambda: predictor.predict(rgb, depth, k, mask[0], [0]),
    }
    words = {"uint16 mm depth": "depth", "zero intrinsics": "intrinsics", "2-D mask": "mask",
             "NaN intrinsics": "intrinsics", "short class_ids": "class_ids"}  # fmt: skip
    bad = []
    for name, call in cases.items():
      try:
        out = call()
        finite = all(
          p is None or all(np.all(np.isfinite(np.asarray(x))) for x in p) for p in out
        )
        if not finite or name != "inf depth":
          bad.append(f"{name}: returned {'non-finite' if not finite else 'silently'}")
      except ValueError as e:
        if name == "inf depth" or words[name] not in str(e):
          bad.append(f"{name}: {str(e)[:80]}")
      except Exception as e:
        bad.append(f"{name}: {type(e).__name__}")
    self.record(fault, "; ".join(bad) or "each refused naming the argument; inf depth dropped, "
                "finite pose", not bad)  # fmt: skip

  def ransac(self, fault):
    import jax

    from sphere_jax.geometry import procrustes

    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3)).astype(np.float32)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = (src @ q.T + 0.1).astype(np.float32)
    src[7] = np.nan
    out = procrustes.ransac_umeyama(jax.random.PRNGKey(0), src, dst, 32, 5)
    rot = np.asarray(out.rotation)
    ok = np.all(np.isfinite(rot)) and np.allclose(rot, q, atol=1e-3)
    self.record(fault, f"1 NaN pair in 50: rotation {'recovered' if ok else 'WRONG/NaN'}, "
                f"{int(np.sum(out.inliers))} inliers", ok)  # fmt: skip

  def readers(self, fault):
    from sphere_jax.data.formats import housecat6d, labels
    from sphere_jax.eval import results_io
    from sphere_jax.io import safe_pickle

    problems, notes = [], []

    def expect(name, path, call, word):
      try:
        call()
        problems.append(f"{name}: accepted")
      except Exception as e:
        if path not in str(e) or word not in str(e):
          problems.append(f"{name}: {type(e).__name__}: {str(e)[:80]}")
        else:
          notes.append(name)

    src_label = os.path.join(self.root, "camera", "train", "00000", "0000_label.pkl")
    good = safe_pickle.read(src_label, what="label file")
    bad_len = os.path.join(self.tmp, "badlen_label.pkl")
    with open(bad_len, "wb") as f:
      pickle.dump({**good, "class_ids": np.asarray(good["class_ids"])[:-1]}, f)
    expect("label lengths", bad_len, lambda: labels.read_label(bad_len), "class_ids")
    k = os.path.join(self.tmp, "intrinsics.txt")
    np.savetxt(k, np.zeros((3, 3)))
    expect("zero intrinsics", k, lambda: housecat6d.read_intrinsics(k), "intrinsics")
    result = _result_dict()
    for name, change, word in (
      ("0-based class ids", {"pred_class_ids": np.array([0]), "gt_class_ids": np.array([0])},
       "class_ids"),
      ("string scores", {"pred_scores": np.array(["0.9"])}, "pred_scores"),
      ("transposed RTs", {"pred_RTs": result["pred_RTs"].transpose(0, 2, 1).copy()}, "pred_RTs"),
    ):  # fmt: skip
      folder = os.path.join(self.tmp, "results_" + name.replace(" ", "_"))
      os.makedirs(folder)
      path = os.path.join(folder, "results_val_00000_0000.pkl")
      with open(path, "wb") as f:
        pickle.dump({**result, **change}, f)
      expect(name, path, lambda folder=folder: results_io.evaluate_folder(folder), word)
    self.record(fault, "; ".join(problems) or f"each named file and field: {', '.join(notes)}",
                not problems)  # fmt: skip

  # -- 10, 11: non-finite loss, bad config -----------------------------------------------------
  def non_finite(self, fault):
    workdir = os.path.join(self.tmp, "nan")
    done = self.train("--config", self.config, "--workdir", workdir, "--config.train.log_every=1",
                      runner="poison")  # fmt: skip
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
      logged = [json.loads(line)["step"] for line in f]
    agree = done.returncode == 1 and "at step 4 " in done.stderr and logged == [1, 2, 3]
    self.record(fault, f"metrics.jsonl logged steps {logged}; {self.last(done)[:150]}",
                agree and self.short(done))  # fmt: skip
    from sphere_jax.io import safe_pickle

    label = os.path.join(self.tmp, "nan_root")
    shutil.copytree(self.root, label)
    path = os.path.join(label, "camera", "train", "00000", "0000_label.pkl")
    raw = safe_pickle.read(path, what="label file")
    raw["translations"] = np.asarray(raw["translations"], np.float32)
    raw["translations"][0, 1] = np.nan
    with open(path, "wb") as f:
      pickle.dump(raw, f)
    done = self.train("--config", self.config, "--workdir", os.path.join(self.tmp, "nan_label"),
                      f"--config.data.root={label}")  # fmt: skip
    named = done.returncode == 1 and path in done.stderr and "translation" in done.stderr
    self.record("10b. a NaN label", self.last(done)[:200], named and self.short(done))

  def bad_config(self, fault):
    from sphere_jax import config as config_lib

    workdir = os.path.join(self.tmp, "flash")
    start = time.time()
    done = self.train("--workdir", workdir, "--config.model.attention=flash")
    seconds = time.time() - start
    clear = (done.returncode == 1 and "model.attention='flash': expected one of" in done.stderr
             and not os.path.exists(workdir) and not os.path.exists(os.path.join(self.tmp, "data"))
             and self.short(done, 2))  # fmt: skip
    missed = []
    registered = config_lib.extensions.REGISTRY_FIELDS  # names a fork may register: checked
    for key in config_lib.CHOICES:  # where they are used (check_registered), the others here
      c = config_lib.default_config().to_dict()
      node = c
      *parents, leaf = key.split(".")
      for part in parents:
        node = node[part]
      node[leaf] = "no_such_value"
      if key in registered:
        try:
          config_lib.check_registered(c, (key,))
          missed.append(key)
        except ValueError as e:
          if f"{key}='no_such_value'" not in str(e):
            missed.append(key)
      elif not any(p.startswith(f"{key}=") for p in config_lib.config_problems(c)):
        missed.append(key)
    self.record(fault, f"{self.last(done)} ({seconds:.0f} s, no workdir); every enum checked"
                + (f", missed {missed}" if missed else ""), clear and not missed)  # fmt: skip


def message_lines(stderr: str) -> list[str]:
  """stderr's lines less the progress bar's (tqdm redraws as \\r or \\n updates)."""
  lines = stderr.replace("\r", "\n").split("\n")
  return [x for x in lines if x.strip() and not re.match(r"\s*[\w ]*:?\s*\d+%\|", x)]


def _snapshot(folder):
  out = {}
  for path, _, files in os.walk(folder):
    for name in files:
      full = os.path.join(path, name)
      with open(full, "rb") as f:
        out[os.path.relpath(full, folder)] = hashlib.sha256(f.read()).hexdigest()
  return out


def _result_dict():
  rt = np.eye(4, dtype=np.float32)
  rt[:3, 3] = (0.1, 0.0, 0.7)
  rt[:3, :3] *= 0.2
  return {
    "image_path": "camera/val/00000/0000",
    "gt_class_ids": np.array([1], np.int32),
    "gt_bboxes": np.zeros((1, 4), np.int32),
    "gt_RTs": rt[None],
    "gt_scales": np.array([[0.5, 0.5, 0.7]], np.float32),
    "gt_handle_visibility": np.ones(1, np.int32),
    "pred_class_ids": np.array([1], np.int32),
    "pred_bboxes": np.zeros((1, 4), np.int32),
    "pred_scores": np.ones(1, np.float32),
    "pred_RTs": rt[None].copy(),
    "pred_scales": np.array([[0.5, 0.5, 0.7]], np.float32),
  }
