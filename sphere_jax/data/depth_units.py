"""Is a depth map in metres? The plausibility check every depth path runs (no OpenCV here).

A depth in the wrong unit used to be posed silently: metres read as millimetres put an object
1 mm away (and its pose behind the camera), 0.1 mm units read as millimetres at ten times its
distance. NOCS, REAL275 and HouseCat6D objects lie about 0.3-5 m from the camera, so the median
measured depth under the masks must lie within `MIN_OBJECT_DEPTH`..`MAX_OBJECT_DEPTH` metres,
and the measured values must not be mostly negative (behind the camera). The readers
(`formats.images.check_object_depth`), `Predictor.predict` and predict.py call it, each naming
what the user can change (the file, `depth_scale`, `--depth_scale`).
"""

import numpy as np

MIN_OBJECT_DEPTH = 0.1  # metres
MAX_OBJECT_DEPTH = 10.0  # metres


def object_depth_problem(depth: np.ndarray, mask: np.ndarray) -> str | None:
  """What is implausible about the depth (metres) under `mask` (H, W) bool, or None.

  Pixels that are NaN, inf or 0 carry no measurement. Finite negative values outnumbering the
  positive ones are objects behind the camera (a -z depth, as OpenGL stores it); otherwise the
  median of the positive values must lie within MIN_OBJECT_DEPTH..MAX_OBJECT_DEPTH metres.
  Nothing measured: None (the sampler skips such an instance).
  """
  values = np.asarray(depth)[np.asarray(mask, bool)]
  values = values[np.isfinite(values)]
  positive = values[values > 0]
  negative = int(np.count_nonzero(values < 0))
  if negative > positive.size:
    return (
      f"{negative} of the {values.size} depth values under the masks are negative (the "
      "objects would be behind the camera: a -z depth?)"
    )
  if positive.size == 0:
    return None
  median = float(np.median(positive))
  if median < MIN_OBJECT_DEPTH:
    return f"the masked objects lie {median:.3g} m away (median), nearer than {MIN_OBJECT_DEPTH} m"
  if median > MAX_OBJECT_DEPTH:
    return f"the masked objects lie {median:.3g} m away (median), farther than {MAX_OBJECT_DEPTH} m"
  return None
