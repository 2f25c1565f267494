"""The pytest plugin (`pytest -p sphere_jax.testing`) and docs/testing.md's fork example: the
example runs as a fork's test file, with the fixtures and the CI profile the plugin gives."""

import os
import re
import shutil
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(REPO, "docs", "examples", "so3_tests.py")

PROBE = """
from hypothesis import settings


def test_plugin_profile_and_fixtures(so3_strategies, so3_rotations, so3_grid_symmetries):
  assert settings.default.max_examples == EXPECTED
  assert so3_rotations.shape == (8, 3, 3) and callable(so3_grid_symmetries)
  assert so3_strategies.rotations is not None
"""


def _pytest(folder, *args):
  env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS="cpu")
  command = [sys.executable, "-m", "pytest", "-p", "sphere_jax.testing", "-p", "no:cacheprovider"]
  return subprocess.run(
    [*command, "-q", "--rootdir", str(folder), *args, str(folder)],
    capture_output=True,
    text=True,
    env=env,
    cwd=str(folder),
  )


def test_docs_testing_md_quotes_the_example_verbatim():
  with open(os.path.join(REPO, "docs", "testing.md")) as f:
    blocks = re.findall(r"```python\n(.*?)```", f.read(), re.S)
  with open(EXAMPLE) as f:
    assert f.read() in blocks


def test_the_fork_example_runs_under_the_plugin_with_the_ci_profile(tmp_path):
  shutil.copy(EXAMPLE, tmp_path / "test_so3.py")  # as a fork's tests/ folder holds it
  (tmp_path / "test_probe.py").write_text(PROBE.replace("EXPECTED", "10"))
  out = _pytest(tmp_path)
  assert out.returncode == 0, out.stdout + out.stderr
  assert "4 passed" in out.stdout  # the probe saw the CI profile's 10 examples


def test_a_named_profile_wins_over_the_plugins_default(tmp_path):
  (tmp_path / "test_probe.py").write_text(PROBE.replace("EXPECTED", "300"))
  out = _pytest(tmp_path, "--hypothesis-profile=sphere-jax-thorough")
  assert out.returncode == 0, out.stdout + out.stderr
