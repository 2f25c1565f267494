"""A result folder's `manifest.json`: which result pickles the run that wrote it meant to write,
and whether it finished, so `evaluate.py --results` never scores a folder cut short or mixed.

A folder of result pickles used to be trusted as complete and current: one cut short by a
`kill -9` or a full disk (12 of 40 images) was scored with exit status 0, and a rerun with
`--max_images 5` into a full run's `--out` left 35 stale pickles that `--results` mixed in.
Now the writers (`eval.runner.write_results`, behind evaluate.py; predict.py) record:

  {"writer": "evaluate.py", "planned": 40, "complete": false, "files": [], ...}   at the start
  {"writer": "evaluate.py", "planned": 40, "complete": true, "files": [40 names], ...}  at the end

(`files`: paths relative to the folder, as `results_io.load_results` finds them), each written
atomically, and `check_folder` compares a folder with its manifest: not finished, files
missing, files it does not list. A folder without a manifest (another method's) is scored
with a warning that its completeness cannot be checked.
"""

import glob
import os
import time
from typing import NamedTuple

from sphere_jax.io import atomic_write

MANIFEST = "manifest.json"


def result_files(folder: str) -> list[str]:
  """The *.pkl under `folder` (recursively), relative to it, sorted (what `--results` reads)."""
  paths = glob.glob(os.path.join(folder, "**", "*.pkl"), recursive=True)
  return sorted(os.path.relpath(p, folder) for p in paths)


def read(folder: str) -> dict | None:
  """The manifest of `folder`, or None (none, or unreadable: reported by `check_folder`)."""
  import json

  try:
    with open(os.path.join(folder, MANIFEST)) as f:
      manifest = json.load(f)
  except (OSError, ValueError):
    return None
  return manifest if isinstance(manifest, dict) else None


def start(folder: str, planned: int, *, writer: str, merge: bool = False, **info) -> dict:
  """Records that `planned` result files are about to be written into `folder`.

  merge: keep the files an earlier run listed (predict.py adds images to one --out); else
  the manifest describes this run alone (the caller removes older pickles).
  """
  old = read(folder) if merge else None
  files = list(old.get("files", [])) if old and old.get("complete") else []
  manifest = {
    "writer": writer,
    "planned": len(files) + int(planned),
    "complete": False,
    "files": files,
    "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    **info,
  }
  atomic_write.write_json(os.path.join(folder, MANIFEST), manifest)
  return manifest


def finish(folder: str, manifest: dict, written: list[str]) -> None:
  """Records the run's end: `written` (paths relative to `folder`) joins the listed files."""
  files = sorted(set(manifest["files"]) | set(written))
  done = {**manifest, "files": files, "planned": len(files), "complete": True}
  done["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
  atomic_write.write_json(os.path.join(folder, MANIFEST), done)


def remove_stale(folder: str) -> int:
  """Deletes the result pickles under `folder` (a writer's own folder, before it writes):
  an earlier run's files never mix with this one's. Returns how many."""
  stale = result_files(folder)
  for name in stale:
    os.remove(os.path.join(folder, name))
  return len(stale)


class FolderCheck(NamedTuple):
  manifest: dict | None  # None: the folder has none
  problems: list[str]  # what does not match it, each a sentence naming files


def check_folder(folder: str) -> FolderCheck:
  """`folder`'s result files against its manifest (if it has one)."""
  manifest = read(folder)
  if manifest is None:
    if os.path.exists(os.path.join(folder, MANIFEST)):
      return FolderCheck({}, [f"{os.path.join(folder, MANIFEST)} does not read as a manifest"])
    return FolderCheck(None, [])
  present = set(result_files(folder))
  listed = set(manifest.get("files", []))
  writer = manifest.get("writer", "the writer")
  problems = []
  if not manifest.get("complete"):
    problems.append(
      f"the {writer} run that writes it did not finish: {len(present)} of the "
      f"{manifest.get('planned', '?')} result files it planned are there (cut short by a kill "
      "or a full disk, or still running?)"
    )
  else:
    missing, extra = sorted(listed - present), sorted(present - listed)
    if missing:
      problems.append(
        f"{len(missing)} of the {len(listed)} result files its {MANIFEST} lists are missing "
        f"(first: {missing[0]})"
      )
    if extra:
      problems.append(
        f"it holds {len(extra)} result files its {MANIFEST} does not list (first: {extra[0]}; "
        "left by another run?)"
      )
  return FolderCheck(manifest, problems)
