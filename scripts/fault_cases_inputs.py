"""The second safety pass's faults, for `scripts/fault_drill.py`: memory-unsafe
pickles, two runs in one workdir, interrupts, depth units, result folders, damaged models, a
real-camera user's inputs, HouseCat6D labels. Mixed into the drill's `Drill` like
`fault_cases.FaultCases`; every case drives a public entry point and calls `self.record`.
"""

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VAL = os.path.join("camera", "val", "00000", "0000")


class InputFaultCases:
  """Cases of the second pass; `Drill` provides the helpers (run, train, copy, record, ...)."""

  # -- 1: memory-unsafe pickles --------------------------------------------------------------
  def memory_pickles(self, fault):
    sys.path.insert(0, os.path.join(REPO, "tests"))
    import pickle_payloads  # tests/pickle_payloads.py: the payloads of the unpickler's tests

    folder = os.path.join(self.tmp, "unsafe_results")
    os.makedirs(folder)
    expected = pickle_payloads.write_group("dtype_edits", folder)
    label = os.path.join(self.tmp, "unsafe_label.pkl")
    with open(label, "wb") as f:  # a label whose model_list is an object array of pointers
      pickle.dump({"class_ids": [1], "model_list": pickle_payloads.DTYPE_EDITS[
        "flags_cleared_frombuffer"][0]}, f, protocol=2)  # fmt: skip
    code = (
      "import glob, sys\n"
      "from sphere_jax.data.formats import labels\n"
      "from sphere_jax.io import safe_pickle\n"
      "for p in [*sorted(glob.glob(sys.argv[1] + '/*.pkl')), sys.argv[2]]:\n"
      "  try:\n"
      "    x = labels.read_label(p) if p == sys.argv[2] else safe_pickle.read(p)\n"
      "    print('LOADED', p, repr(x)[:50])\n"  # a misread pointer would kill it here
      "  except ValueError as e:\n"
      "    print('REFUSED', e)\n"
    )
    done = self.run("-c", code, folder, label)
    lines = done.stdout.splitlines()
    refused = [x for x in lines if x.startswith("REFUSED")]
    ev = self.run(os.path.join(REPO, "evaluate.py"), "--results", folder, timeout=200)
    clear = (done.returncode == 0 and len(refused) == len(expected) + 1
             and all(folder in x or label in x for x in refused)
             and ev.returncode == 1 and self.short(ev))  # fmt: skip
    outcome = (f"{len(refused)}/{len(expected) + 1} payloads (dtype state edits, raw-bytes builds, "
               f"nested, protocols 0-5, a label) refused in a child that did not crash (rc "
               f"{done.returncode}); evaluate.py: {self.last(ev)[:150]}")  # fmt: skip
    self.record(fault, outcome, clear)

  # -- 2, 6: a second run in the workdir; SIGTERM, Ctrl-C --------------------------------------
  def _slow_resume(self, name, **popen):
    """A resume of a copy of the trained run (step 8) whose every batch waits 60 s: returned
    once it sleeps inside the loop, with its stdout / stderr files."""
    workdir = self.copy(name)
    out, err = (os.path.join(self.tmp, f"{name}.{x}") for x in ("out", "err"))
    proc = subprocess.Popen(
      [sys.executable, self.runner, "slow", "--workdir", workdir, "--resume",
       "--config.train.num_steps=16"],
      env=self.env, cwd=self.tmp, stdout=open(out, "w"), stderr=open(err, "w"), **popen,
    )  # fmt: skip
    deadline = time.time() + 300
    while "resumed from" not in open_or_empty(out) and proc.poll() is None:
      if time.time() > deadline:
        break
      time.sleep(0.5)
    time.sleep(5)  # past the config and log set-up: asleep before step 9
    return workdir, proc, out, err

  def second_run_and_sigterm(self, fault):
    workdir, proc, _, err_file = self._slow_resume("busy")
    second = self.train("--workdir", workdir, "--resume", timeout=200)
    lines = [x for x in second.stderr.strip().splitlines() if x.strip()]
    named = second.returncode == 1 and len(lines) == 1 and f"pid {proc.pid}" in lines[0]
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=200)
    err = open_or_empty(err_file)
    err_lines = [x for x in err.strip().splitlines() if x.strip()]
    want = "interrupted by SIGTERM at step 8; the last checkpoint is step 8; resume with:"
    stopped = proc.returncode == 143 and len(err_lines) == 1 and err_lines[0].startswith(want)
    self.record(fault, f"2nd run: {lines[0][:110] if lines else second.stderr[-200:]} / "
                f"SIGTERM: rc {proc.returncode}: {err_lines[-1][:120] if err_lines else ''}",
                named and stopped)  # fmt: skip

  def ctrl_c(self, fault):
    workdir, proc, _, err_file = self._slow_resume("ctrl_c", start_new_session=True)
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole process group
    proc.wait(timeout=200)
    err = open_or_empty(err_file)
    err_lines = [x for x in err.strip().splitlines() if x.strip()]
    ok = (proc.returncode == 130 and len(err_lines) == 1
          and err_lines[0].startswith("interrupted by Ctrl-C at step 8; the last checkpoint is "
                                      "step 8; resume with:"))  # fmt: skip
    kept = os.path.isdir(os.path.join(workdir, "checkpoints", "8"))
    self.record(fault, f"rc {proc.returncode}, {len(err_lines)} line: "
                f"{err_lines[-1][:140] if err_lines else err[-300:]}", ok,
                "no" if kept else "checkpoint 8 lost")  # fmt: skip

  # -- 3: --resume without config.json, unknown fields -----------------------------------------
  def resume_config(self, fault):
    empty = os.path.join(self.tmp, "no_config")
    os.makedirs(empty)
    done = self.train("--workdir", empty, "--resume", timeout=200)
    one = done.returncode == 1 and len(done.stderr.strip().splitlines()) == 1
    one &= "config.json not found" in done.stderr and not os.path.exists(
      os.path.join(self.tmp, "data"))  # fmt: skip
    workdir = self.copy("unknown_fields")
    path = os.path.join(workdir, "config.json")
    saved = json.load(open(path))
    saved["model"]["widht"] = 48
    json.dump(saved, open(path, "w"))
    res = self.train("--workdir", workdir, "--resume", timeout=200)
    refused = res.returncode == 1 and "unknown fields model.widht" in res.stderr
    ev = self.run(os.path.join(REPO, "evaluate.py"), "--workdir", workdir, "--max_images", "1",
                  "--overlays", "0", timeout=300)  # fmt: skip
    warned = ev.returncode == 0 and "warning: " in ev.stderr and "model.widht" in ev.stderr
    outcome = (f"no config.json: {self.last(done)[:110]} / unknown field: resume "
               f"{'refused' if refused else 'NOT refused'}, evaluate "
               f"{'warned' if warned else 'did NOT warn'}")  # fmt: skip
    self.record(fault, outcome, one and refused and warned)

  # -- 4: depth units ------------------------------------------------------------------------
  def depth_units(self, fault):
    src = os.path.join(self.root, VAL)
    mm = cv2.imread(src + "_depth.png", cv2.IMREAD_UNCHANGED).astype(np.float64)
    folder = os.path.join(self.tmp, "units")
    os.makedirs(folder)
    metres = os.path.join(folder, "metres.npy")
    np.save(metres, (mm / 1000).astype(np.float32))
    # The RealSense capture the faults were met on: its objects at 0.9 m (read at 1e-4 m per
    # unit: 9 cm) and 1.08 m (at 0.01 m per unit: 10.8 m); the tiny set's scaled to those.
    ids = cv2.imread(src + "_mask.png", cv2.IMREAD_UNCHANGED)[..., 2]
    median = np.median(mm[(ids != 255) & (mm > 0)])
    near, far = os.path.join(folder, "near_depth.png"), os.path.join(folder, "far_depth.png")
    cv2.imwrite(near, np.clip(mm * 900 / median, 0, 65535).astype(np.uint16))
    cv2.imwrite(far, np.clip(mm * 1080 / median, 0, 65535).astype(np.uint16))
    photo = os.path.join(folder, "photo.png")
    rgba = cv2.imread(src + "_color.png")
    cv2.imwrite(photo, np.dstack([rgba, np.full(rgba.shape[:2], 255, np.uint8)]))
    cases = [("metres read as mm", metres, "0.001", "nearer than 0.1"),
             ("mm at 1e-4 m (objects at 0.9 m)", near, "0.0001", "nearer than 0.1"),
             ("mm at 0.01 m (objects at 1.08 m)", far, "0.01", "farther than 10.0"),
             ("a 4-channel photo", photo, "0.001", "a colour image, not depth")]  # fmt: skip
    bad = []
    for i, (name, depth, scale, word) in enumerate(cases):
      done = self.run(os.path.join(REPO, "predict.py"), "--workdir", self.workdir, "--rgb",
                      src + "_color.png", "--depth", depth, "--masks", src + "_mask.png",
                      "--intrinsics", "camera", "--depth_scale", scale, "--out",
                      os.path.join(folder, f"out{i}"), timeout=300)  # fmt: skip
      ok = done.returncode == 1 and word in done.stderr and depth in done.stderr
      ok &= ("--depth_scale" in done.stderr or "photo" in name) and self.short(done)
      if not ok:
        bad.append(f"{name}: rc {done.returncode} {self.last(done)[:100]}")
    self.record(fault, "; ".join(bad) or "4 wrong units refused naming --depth and the file "
                "(--depth_scale for the 3 units; bounds 0.1..10 m)", not bad)  # fmt: skip

  # -- 5: result folders ---------------------------------------------------------------------
  def result_folders(self, fault):
    workdir = self.copy("folders")
    out = os.path.join(self.tmp, "folders_eval")
    ev = lambda *a: self.run(os.path.join(REPO, "evaluate.py"), "--workdir", workdir,  # noqa: E731
                             "--overlays", "0", "--out", out, *a, timeout=400)  # fmt: skip
    full = ev()
    results = os.path.join(out, "results")
    count = len([n for n in os.listdir(results) if n.endswith(".pkl")])
    manifest = json.load(open(os.path.join(results, "manifest.json")))
    manifest["complete"] = False  # as a kill -9 mid-run leaves it
    json.dump(manifest, open(os.path.join(results, "manifest.json"), "w"))
    first = sorted(n for n in os.listdir(results) if n.endswith(".pkl"))[0]
    os.remove(os.path.join(results, first))
    cut = self.run(os.path.join(REPO, "evaluate.py"), "--results", results, timeout=200)
    refused = cut.returncode == 1 and "did not finish" in cut.stderr and self.short(cut)
    short_run = ev("--max_images", "2")
    left = sorted(n for n in os.listdir(results) if n.endswith(".pkl"))
    rescored = self.run(os.path.join(REPO, "evaluate.py"), "--results", results, timeout=200)
    clean = (short_run.returncode == 0 and len(left) == 2 and "removed" in short_run.stdout
             and rescored.returncode == 0)  # fmt: skip
    self.record(fault, f"full run {count} pickles; cut short: {self.last(cut)[:90]}; rerun with "
                f"--max_images 2 left {len(left)} pickles", full.returncode == 0 and refused
                and clean)  # fmt: skip

  # -- 6: damaged exports, disk full ---------------------------------------------------------
  def damaged_export(self, fault):
    model = os.path.join(self.tmp, "model.jaxexport")
    done = self.run("-m", "sphere_jax.cli.export", "--workdir", self.workdir, "--out", model,
                    "--platforms", "cpu", timeout=400)  # fmt: skip
    if done.returncode:
      return self.record(fault, f"export failed: {self.last(done)}", False)
    data = open(model, "rb").read()
    with np.load(model, allow_pickle=False) as files:
      arrays = {k: files[k] for k in files.files}
    variants = {"truncated": None, "garbled": "function", "reshaped": "weight_00003",
                "nan": "weight_00002"}  # fmt: skip
    bad = []
    for name, key in variants.items():
      path = os.path.join(self.tmp, f"{name}.jaxexport")
      if key is None:
        open(path, "wb").write(data[: len(data) // 2])
      else:
        changed = dict(arrays)
        if name == "garbled":
          changed[key] = np.frombuffer(bytes(b ^ 0x5A for b in arrays[key].tobytes()), np.uint8)
        elif name == "reshaped":
          changed[key] = arrays[key].reshape(-1)
        else:
          changed[key] = arrays[key] * np.nan
        with open(path, "wb") as f:
          np.savez(f, **changed)
      src = os.path.join(self.root, VAL)
      run = self.run(os.path.join(REPO, "predict.py"), "--model", path, "--rgb",
                     src + "_color.png", "--depth", src + "_depth.png", "--masks",
                     src + "_mask.png", "--intrinsics", "camera", "--out",
                     os.path.join(self.tmp, f"{name}_out"), timeout=300)  # fmt: skip
      if not (run.returncode == 1 and path in self.last(run) and self.short(run)):
        bad.append(f"{name}: {self.last(run)[:100]}")
    from sphere_jax.io import atomic_write

    target = os.path.join(self.tmp, "full", "results_0000.pkl")

    def full_disk(tmp):
      raise OSError(28, os.strerror(28))

    try:
      atomic_write.write_atomic(target, full_disk)
      bad.append("disk full: no error")
    except OSError as e:
      if target not in str(e):
        bad.append(f"disk full: {e}")
    self.record(fault, "; ".join(bad) or "truncated, garbled, reshaped and NaN models each "
                "named at load by predict.py; a full disk names the file", not bad)  # fmt: skip

  def study_interrupt(self, fault):
    out = os.path.join(self.tmp, "study")
    proc = subprocess.Popen(
      [sys.executable, "-m", "sphere_jax.cli.study", "--config", self.config, "--out", out,
       "--vary", "train.keep_checkpoints=2,3"],
      env=self.env, cwd=self.tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    log = os.path.join(out, "train.keep_checkpoints=2", "seed1", "study_train.log")
    deadline = time.time() + 300
    while "training" not in open_or_empty(log) and proc.poll() is None:
      if time.time() > deadline:
        break
      time.sleep(1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    err_lines = [x for x in err.strip().splitlines() if x.strip()]
    child = open_or_empty(log).strip().splitlines()[-1:] or [""]
    ok = (proc.returncode == 143 and len(err_lines) == 1
          and err_lines[0].startswith("interrupted by SIGTERM during run train.keep")
          and child[0].startswith("interrupted by SIGTERM"))  # fmt: skip
    self.record(fault, f"study rc {proc.returncode}: {err_lines[-1][:90] if err_lines else ''}; "
                f"its run: {child[0][:60]}", ok)  # fmt: skip

  # -- 7: a real-camera user's inputs --------------------------------------------------------
  def camera_inputs(self, fault):
    src = os.path.join(self.root, VAL)
    folder = os.path.join(self.tmp, "camera_user")
    os.makedirs(folder)
    ids = cv2.imread(src + "_mask.png", cv2.IMREAD_UNCHANGED)[..., 2]
    first = int(np.unique(ids[ids != 255])[0])
    binary = os.path.join(folder, "cup.png")
    cv2.imwrite(binary, np.where(ids == first, 255, 0).astype(np.uint8))
    out = os.path.join(folder, "out")
    predict = lambda masks, *a: self.run(  # noqa: E731
      os.path.join(REPO, "predict.py"), "--workdir", self.workdir, "--rgb", src + "_color.png",
      "--depth", src + "_depth.png", "--masks", masks, "--intrinsics", "camera", "--out", out,
      *a, timeout=400)  # fmt: skip
    bad = []
    no_class = predict(binary)
    if not (no_class.returncode == 1 and "single binary mask" in no_class.stderr):
      bad.append(f"binary mask without --classes: {self.last(no_class)[:80]}")
    posed = predict(binary, "--classes", "mug")
    doc = json.load(open(os.path.join(out, "0000_poses.json"))) if posed.returncode == 0 else {}
    boxes = [i["bbox"] for i in doc.get("instances", [])]
    ys, xs = np.nonzero(ids == first)
    if boxes != [[int(ys.min()), int(xs.min()), int(ys.max()) + 1, int(xs.max()) + 1]]:
      bad.append(f"binary mask: boxes {boxes}, rc {posed.returncode} {self.last(posed)[:80]}")
    depth_as_masks = predict(src + "_depth.png", "--classes", "mug", "--overwrite")
    if not (depth_as_masks.returncode == 1 and "is not an instance mask" in depth_as_masks.stderr):
      bad.append(f"depth as --masks: {self.last(depth_as_masks)[:80]}")
    again = predict(binary, "--classes", "mug")
    if not (again.returncode == 1 and "--overwrite" in again.stderr):
      bad.append(f"same image names again: {self.last(again)[:80]}")
    scored = self.run(os.path.join(REPO, "evaluate.py"), "--results", out, "--gt", self.root,
                      "--out", os.path.join(folder, "report"), timeout=300)  # fmt: skip
    if scored.returncode or not os.path.isfile(os.path.join(folder, "report", "metrics.json")):
      bad.append(f"--gt scoring: {self.last(scored)[:80]}")
    over = self.run(os.path.join(REPO, "evaluate.py"), "--workdir", self.workdir,
                    f"--config.data.root={folder}/nowhere", timeout=300)  # fmt: skip
    if not (over.returncode == 1 and "nowhere" in over.stderr and "Unknown" not in over.stderr):
      bad.append(f"evaluate --config.a.b=V: {self.last(over)[:80]}")
    as_config = self.train("--config", os.path.join(self.workdir, "config.json"), timeout=100)
    if not (as_config.returncode == 2 and len(as_config.stderr.strip().splitlines()) == 1):
      bad.append(f"config.json as --config: {self.last(as_config)[:80]}")
    summary = [x for x in posed.stdout.splitlines() if x.startswith("posed")]
    self.record(fault, "; ".join(bad) or "binary mask = 1 object (refused without --classes), "
                "depth as --masks refused, no overwrite without --overwrite, --gt scores, "
                "--config.a.b=V reaches evaluate, config.json as --config: 1 line; "
                + (summary[0][:80] if summary else ""), not bad)  # fmt: skip

  def prepare_names_files(self, fault):
    root = os.path.join(self.tmp, "prepare_root")
    shutil.copytree(self.root, root)
    shutil.rmtree(os.path.join(root, "obj_models"), ignore_errors=True)
    done = self.run("-m", "sphere_jax.cli.prepare", "--root", root, "--splits", "camera_val",
                    "--quiet", timeout=300)  # fmt: skip
    named = "no object model size" in done.stdout and "looked for" in done.stdout
    self.record(fault, [x for x in done.stdout.splitlines() if "looked for" in x][:1][0][:160]
                if named else f"rc {done.returncode}: {done.stdout[-200:]}", named)  # fmt: skip

  def housecat_labels(self, fault):
    from sphere_jax.data.formats import housecat6d
    from sphere_jax.train import loop

    root = os.path.join(self.tmp, "housecat")
    rotation = np.eye(3, dtype=np.float32)
    good = {"instance_ids": [1], "class_ids": [2], "bboxes": np.array([[1, 1, 5, 5]]),
            "rotations": rotation[None], "translations": np.array([[0, 0, 0.8]], np.float32),
            "gt_scales": np.array([[0.1, 0.2, 0.1]], np.float32)}  # fmt: skip
    faults = {"ok": {}, "zero_size": {"gt_scales": np.zeros((1, 3), np.float32)},
              "negative_corner": {"bboxes": np.array([[-3, 1, 5, 5]])},
              "missing_key": {"translations": None},
              "near_rotation": {"rotations": rotation[None] * 1.002}}  # fmt: skip
    for i, change in enumerate(faults.values()):
      scene = os.path.join(root, "scene1-10" if i % 2 else "", f"scene{i:02d}")
      os.makedirs(os.path.join(scene, "rgb"))
      os.makedirs(os.path.join(scene, "labels"))
      cv2.imwrite(os.path.join(scene, "rgb", "000000.png"), np.zeros((8, 8, 3), np.uint8))
      np.savetxt(os.path.join(scene, "intrinsics.txt"), [[100, 0, 4], [0, 100, 4], [0, 0, 1]])
      label = {k: v for k, v in {**good, **change}.items() if v is not None}
      with open(os.path.join(scene, "labels", "000000_label.pkl"), "wb") as f:
        pickle.dump(label, f)
    try:
      housecat6d.HouseCat6DTrainSource(root)
      all_named = False
    except ValueError as e:
      lines = str(e).splitlines()
      all_named = lines[0].startswith("3 label files") and len(lines) == 4
    source = housecat6d.HouseCat6DTrainSource(root, skip_bad_labels=True)
    workdir = os.path.join(self.tmp, "housecat_workdir")
    os.makedirs(workdir)
    loop._report_labels(workdir, source.bad_labels, source.repaired)
    listed = open_or_empty(os.path.join(workdir, "skipped_labels.txt")).count("\n")
    ok = all_named and len(source) == 2 and listed == 3 and len(source.repaired) == 1
    self.record(
      fault,
      f"3 bad labels named at once: {all_named}; --skip_bad_labels: "
      f"{len(source)} instances kept (nested scene1-10/ read), {listed} listed in "
      f"skipped_labels.txt, {len(source.repaired)} rotation re-orthonormalised",
      ok,
    )


def open_or_empty(path: str) -> str:
  try:
    with open(path) as f:
      return f.read()
  except OSError:
    return ""
