"""What `predict.py` reads besides the masks: which images, their colour and depth, the camera.

Images are one file each (`--rgb`, `--depth`, `--masks`) or folders whose files pair up by stem:
the file name without its extension and without a role suffix (`_color`, `_rgb`, `_depth`,
`_mask`), so the official NOCS layout (`0000_color.png`, `0000_depth.png`, `0000_mask.png` in one
folder) and HouseCat6D's (`rgb/000000.png`, `depth/000000.png`, `instance/000000.png`) both pair
up. Every error names the flag and the file at fault.
"""

import glob
import os
import re
from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax.data.formats import housecat6d, images, labels, nocs

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
ROLE_SUFFIXES = ("_color", "_rgb", "_depth", "_mask")
# Files of the NOCS layout (and predict.py's overlays) beside colour images that are not ones.
_NOT_COLOR = ("_depth", "_mask", "_coord", "_composed", "_overlay")
DATASET_INTRINSICS = ("camera", "real", "housecat6d")


class ImageFiles(NamedTuple):
  """The files of one image to predict."""

  stem: str  # names the outputs: <stem>_poses.json, results_<stem>.pkl, <stem>_overlay.png
  rgb: str
  depth: str
  masks: str  # a NOCS-style id PNG, a folder of binary mask PNGs, or a results_*.pkl
  meta: str | None  # what gives each instance id its class: a NOCS *_meta.txt or a HouseCat6D
  # labels/*_label.pkl, where there is one


def stem_of(path: str) -> str:
  """'0000' for '.../0000_color.png'; '000000' for '.../rgb/000000.png'."""
  stem = os.path.splitext(os.path.basename(path))[0]
  for suffix in ROLE_SUFFIXES:
    if stem.endswith(suffix) and len(stem) > len(suffix):
      return stem[: -len(suffix)]
  return stem


def mask_kind(path: str) -> str:
  """'pickle' (a segmentation-results file), 'folder' (binary masks) or 'ids' (an id PNG)."""
  if os.path.isdir(path):
    return "folder"
  return "pickle" if path.endswith(".pkl") else "ids"


def meta_beside(mask_path: str) -> str | None:
  """The class file of an id mask, if it exists: NOCS's `X_meta.txt` beside `X_mask.png`, or
  HouseCat6D's `<scene>/labels/N_label.pkl` for `<scene>/instance/N.png`."""
  if mask_path.endswith("_mask.png"):
    meta = mask_path[: -len("_mask.png")] + "_meta.txt"
  else:
    folder, name = os.path.split(os.path.abspath(mask_path))
    if os.path.basename(folder) != "instance":
      return None
    stem = os.path.splitext(name)[0]
    meta = os.path.join(os.path.dirname(folder), "labels", f"{stem}_label.pkl")
  return meta if os.path.isfile(meta) else None


def list_images(rgb: str, depth: str, masks: str, meta: str | None = None) -> list[ImageFiles]:
  """The images of `--rgb/--depth/--masks` (files, or folders paired by stem), sorted by stem.

  `meta`: a NOCS `*_meta.txt` or HouseCat6D `*_label.pkl` (with file inputs), or a folder of
  `<stem>_meta.txt` / `<stem>_label.pkl` (with folders); default: `meta_beside` each id mask.
  """
  for flag, path in (("--rgb", rgb), ("--depth", depth), ("--masks", masks)):
    if not path:
      raise ValueError(f"{flag} is required")
    if not os.path.exists(path):
      raise FileNotFoundError(f"{flag} {path}: no such file or folder")
  if meta is not None and not os.path.exists(meta):
    raise FileNotFoundError(f"--meta {meta}: no such file or folder")
  if os.path.isfile(rgb):
    if not os.path.isfile(depth):
      raise ValueError(f"--rgb {rgb} is a file but --depth {depth} is not: give one of each")
    if meta is not None and not os.path.isfile(meta):
      raise ValueError(f"--rgb {rgb} is a file but --meta {meta} is not: give one of each")
    if meta is not None and mask_kind(masks) != "ids":
      raise ValueError(f"--meta gives the classes of an id mask PNG; --masks {masks} is not one")
    files = ImageFiles(stem_of(rgb), rgb, depth, masks, meta or _auto_meta(masks))
    return [files]
  for flag, path in (("--depth", depth), ("--masks", masks)):
    if not os.path.isdir(path):
      raise ValueError(f"--rgb {rgb} is a folder but {flag} {path} is not: give folders for both")
  if meta is not None and not os.path.isdir(meta):
    raise ValueError(f"--rgb {rgb} is a folder but --meta {meta} is not")
  out = []
  for stem, rgb_path in _color_images(rgb):
    names = [f"{stem}_depth.png", f"{stem}.png", f"{stem}_depth.npy", f"{stem}.npy"]
    depth_path = _one_file("--depth", depth, stem, names, exclude=rgb_path)
    mask_path = _mask_for(masks, stem, rgb_path, exclude=(rgb_path, depth_path))
    meta_path = None
    if meta is not None and mask_kind(mask_path) == "ids":
      names = [f"{stem}_meta.txt", f"{stem}_label.pkl"]
      meta_path = _one_file("--meta", meta, stem, names, exclude=mask_path)
    meta_path = meta_path or _auto_meta(mask_path)
    out.append(ImageFiles(stem, rgb_path, depth_path, mask_path, meta_path))
  return out


def _auto_meta(mask_path: str) -> str | None:
  return meta_beside(mask_path) if mask_kind(mask_path) == "ids" else None


def _color_images(folder: str) -> list[tuple[str, str]]:
  """(stem, path) of the colour images of a folder: its `*_color.*` files where it has any."""
  names = sorted(
    n for n in os.listdir(folder) if os.path.splitext(n)[1].lower() in IMAGE_EXTENSIONS
  )
  names = [n for n in names if os.path.isfile(os.path.join(folder, n))]
  color = [n for n in names if os.path.splitext(n)[0].endswith("_color")]
  if not color:
    color = [n for n in names if not os.path.splitext(n)[0].endswith(_NOT_COLOR)]
  if not color:
    raise FileNotFoundError(f"--rgb {folder}: no colour images ({', '.join(IMAGE_EXTENSIONS)})")
  seen: dict[str, str] = {}
  for name in color:
    stem = stem_of(name)
    if stem in seen:
      raise ValueError(f"--rgb {folder}: {seen[stem]} and {name} are both image {stem!r}")
    seen[stem] = name
  return [(stem, os.path.join(folder, name)) for stem, name in seen.items()]


def _one_file(flag: str, folder: str, stem: str, names: list[str], exclude: str) -> str:
  found = [os.path.join(folder, n) for n in names]
  found = [p for p in found if os.path.isfile(p) and not _same(p, exclude)]
  if not found:
    raise FileNotFoundError(f"{flag} {folder}: no file for image {stem!r} (looked for {names})")
  if len(found) > 1:
    raise ValueError(f"{flag} {folder}: several files for image {stem!r}: {found}")
  return found[0]


def _same(a: str, b: str) -> bool:
  return os.path.abspath(a) == os.path.abspath(b)


def _mask_for(folder: str, stem: str, rgb_path: str, exclude: tuple[str, ...]) -> str:
  """The masks of image `stem` in a `--masks` folder: `<stem>_mask.png` / `<stem>.png` (an id
  PNG), a sub-folder `<stem>/` (binary masks) or a `results_*_<stem>.pkl` (NOCS results names
  `results_<split>_<scene>_<image>.pkl`; several images of one stem are told apart by the
  colour image's folder name, the scene)."""
  found = [os.path.join(folder, n) for n in (f"{stem}_mask.png", f"{stem}.png")]
  found = [p for p in found if os.path.isfile(p) and not any(_same(p, e) for e in exclude)]
  if os.path.isdir(os.path.join(folder, stem)):
    found.append(os.path.join(folder, stem))
  pickles = [
    p
    for p in sorted(glob.glob(os.path.join(folder, "results_*.pkl")))
    if os.path.basename(p) == f"results_{stem}.pkl" or p.endswith(f"_{stem}.pkl")
  ]
  if len(pickles) > 1:
    scene = os.path.basename(os.path.dirname(os.path.abspath(rgb_path)))
    pickles = [p for p in pickles if p.endswith(f"_{scene}_{stem}.pkl")] or pickles
  if len(pickles) > 1:
    raise ValueError(f"--masks {folder}: several results pickles match image {stem!r}: {pickles}")
  found += pickles
  if not found:
    raise FileNotFoundError(
      f"--masks {folder}: no masks for image {rgb_path} (looked for {stem}_mask.png, {stem}.png, "
      f"a folder {stem}/ and results_*_{stem}.pkl)"
    )
  if len(found) > 1:
    raise ValueError(f"--masks {folder}: several masks match image {stem!r}: {found}")
  return found[0]


def load_rgb(path: str) -> np.ndarray:
  """(H, W, 3) uint8 RGB; a missing or undecodable file names itself."""
  return images.load_color(path)


def load_depth(path: str, depth_scale: float) -> np.ndarray:
  """(H, W) float32 metres, 0 where there is no measurement (0, negative, NaN, inf).

  `path`: a single-channel uint16 PNG, a NOCS 3-channel encoded depth PNG (CAMERA's
  G * 256 + R, background 32001: decoded as `images.load_depth` does; a colour image is
  refused), or a 2-D `.npy`; `depth_scale` metres per stored unit. The division by the units
  per metre repeats the dataset readers' `mm / 1000.0` in float32, so a PNG gives evaluate's
  metres bit for bit.
  """
  metres = load_depth_as_stored(path, depth_scale)
  with np.errstate(invalid="ignore"):
    return np.where(np.isfinite(metres) & (metres > 0), metres, np.float32(0))


def load_depth_as_stored(path: str, depth_scale: float) -> np.ndarray:
  """`load_depth` before invalid values become 0 (negative and non-finite ones kept: a -z depth
  is told apart from holes by `depth_units.object_depth_problem`)."""
  check_depth_scale(depth_scale)
  if path.endswith(".npy"):
    try:
      raw = np.load(path, allow_pickle=False)  # an object array would need pickle: refused
    except (OSError, ValueError) as e:
      raise ValueError(f"--depth {path}: cannot read it as a NumPy array: {e}") from e
    if raw.ndim != 2 or raw.dtype.kind not in "iuf":
      raise ValueError(f"--depth {path}: a {raw.dtype} array of shape {raw.shape}; want (H, W)")
  else:
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED) if os.path.isfile(path) else None
    if raw is None:
      raise ValueError(f"--depth {path}: cannot read it (missing, corrupt or not an image)")
    if raw.ndim == 3 and raw.shape[2] in (3, 4) and raw.dtype == np.uint8:
      try:
        raw = images.decode_encoded_depth(raw, path)
      except ValueError as e:
        raise ValueError(f"--depth {e}") from None
    elif not (raw.ndim == 2 and raw.dtype == np.uint16):
      raise ValueError(
        f"--depth {path}: dtype {raw.dtype}, shape {raw.shape}; want a uint16 (H, W) PNG, a NOCS "
        "3-channel encoded depth PNG, or a .npy"
      )
  with np.errstate(invalid="ignore", over="ignore"):
    return raw.astype(np.float32) / np.float32(1.0 / depth_scale)


def check_depth_scale(depth_scale: float) -> None:
  if not (np.isfinite(depth_scale) and depth_scale > 0):
    raise ValueError(f"--depth_scale must be a positive number of metres per unit: {depth_scale}")


_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _numbers(text: str) -> list[float] | None:
  """The numbers of a text separated by commas and/or whitespace, None if anything else."""
  fields = [f for f in re.split(r"[,\s]+", text.strip()) if f]
  if not fields or not all(re.fullmatch(_NUMBER, f) for f in fields):
    return None
  return [float(f) for f in fields]


class Intrinsics:
  """`--intrinsics`: fixed numbers, or per image (HouseCat6D's per-scene `intrinsics.txt`).

  Forms: 'camera' / 'real' (the NOCS cameras), 'housecat6d' (`<scene>/intrinsics.txt` for an
  image `<scene>/rgb/NNNNNN.png`), four numbers 'fx,fy,cx,cy', or a text file holding a 3x3
  matrix (HouseCat6D's `intrinsics.txt`) or four numbers.
  """

  def __init__(self, spec: str):
    self.spec = spec
    self.per_scene = spec == "housecat6d"
    self._fixed = None if self.per_scene else _parse_fixed(spec)
    self._scenes: dict[str, np.ndarray] = {}

  def for_image(self, rgb_path: str) -> np.ndarray:
    """(4,) float32 (fx, fy, cx, cy) of the image at `rgb_path`."""
    if self._fixed is not None:
      return self._fixed.copy()
    scene = os.path.dirname(os.path.dirname(os.path.abspath(rgb_path)))
    path = os.path.join(scene, "intrinsics.txt")
    if path not in self._scenes:
      if not os.path.isfile(path):
        raise FileNotFoundError(
          f"--intrinsics housecat6d: no {path} for image {rgb_path} (HouseCat6D keeps one per "
          "scene, beside the rgb/ folder)"
        )
      self._scenes[path] = housecat6d.read_intrinsics(path)
    return self._scenes[path].copy()


def _parse_fixed(spec: str) -> np.ndarray:
  if spec in ("camera", "real"):
    return nocs.intrinsics_for(spec)
  source = f"--intrinsics {spec!r}"
  if os.path.isfile(spec):
    with open(spec) as f:
      values = _numbers(f.read())
    source = f"--intrinsics file {spec}"
    if values is None or len(values) not in (4, 9):
      count = "text that is not numbers" if values is None else f"{len(values)} numbers"
      raise ValueError(f"{source} holds {count}; want a 3x3 matrix or fx, fy, cx, cy")
  else:
    values = _numbers(spec)
    if values is None or len(values) != 4:
      raise ValueError(
        f"{source} is neither a file, four numbers fx,fy,cx,cy, nor one of "
        f"{', '.join(DATASET_INTRINSICS)}"
      )
  if len(values) == 9:
    k = np.array(values).reshape(3, 3)
    # The pinhole model here has no skew and a [0, 0, 1] last row: anything else would be
    # dropped without a word, so it is refused.
    if k[0, 1] != 0 or k[1, 0] != 0 or np.any(k[2] != [0, 0, 1]):
      raise ValueError(
        f"{source} is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: {k.tolist()} (skew or a "
        "transposed matrix?)"
      )
    values = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
  return labels.check_intrinsics(source, values)


def parse_classes(spec: str | None, class_names: tuple[str, ...]) -> np.ndarray | None:
  """`--classes 'bottle,mug'` or '1,6' (1-based, as NOCS files number them) -> 0-based ids."""
  if spec is None or not spec.strip():
    return None
  lower = [n.lower() for n in class_names]
  ids = []
  for item in (f.strip() for f in spec.split(",")):
    if re.fullmatch(r"\d+", item):
      number = int(item)
      if not 1 <= number <= len(class_names):
        hint = " (ids are 1-based, as in the NOCS files)" if number == 0 else ""
        raise ValueError(
          f"--classes: id {number} is outside 1..{len(class_names)}{hint}; this model's classes "
          f"are {', '.join(f'{i + 1}={n}' for i, n in enumerate(class_names))}"
        )
      ids.append(number - 1)
    elif item.lower() in lower:
      ids.append(lower.index(item.lower()))
    else:
      raise ValueError(
        f"--classes: unknown class {item!r}; this model knows {', '.join(class_names)}"
      )
  return np.asarray(ids, np.int32)
