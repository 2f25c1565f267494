"""Training metrics on disk: `metrics.jsonl` (one JSON object per logged step) and curves.png.

The JSONL file is appended and flushed per line, so a crash loses nothing already logged; on
resume, lines beyond the resumed step are dropped so the log matches the run it describes.
"""

import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


class MetricsLog:
  def __init__(self, workdir: str, *, resume_step: int | None = None, enabled: bool = True):
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.plot_path = os.path.join(workdir, "curves.png")
    self.enabled = enabled
    if not enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    if resume_step is None:
      open(self.path, "w").close()
    elif os.path.exists(self.path):
      kept = [r for r in self.read() if r["step"] <= resume_step]
      with open(self.path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in kept)

  def write(self, step: int, metrics: dict) -> None:
    if not self.enabled:
      return
    record = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(record) + "\n")

  def read(self) -> list[dict]:
    if not os.path.exists(self.path):
      return []
    with open(self.path) as f:
      return [json.loads(line) for line in f if line.strip()]

  def plot(self) -> None:
    """Plots every logged metric against the step into curves.png (one panel per metric)."""
    records = self.read()
    if not self.enabled or not records:
      return
    keys = [k for k in records[-1] if k != "step"]
    cols = 3
    rows = -(-len(keys) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    steps = [r["step"] for r in records]
    for ax, key in zip(axes.flat, keys):
      ax.plot(steps, [r.get(key, float("nan")) for r in records])
      ax.set_title(key)
      ax.set_xlabel("step")
      if key in ("loss", "corr", "t", "s") and all(r.get(key, 1) > 0 for r in records):
        ax.set_yscale("log")
    for ax in list(axes.flat)[len(keys) :]:
      ax.axis("off")
    fig.tight_layout()
    tmp = self.plot_path + ".tmp.png"
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, self.plot_path)
