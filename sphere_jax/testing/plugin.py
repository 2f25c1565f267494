"""The pytest plugin of `sphere_jax.testing`: `pytest -p sphere_jax.testing` (or
`pytest_plugins = ["sphere_jax.testing.plugin"]` in a fork's conftest.py).

It loads the hypothesis profile 'sphere-jax-ci' (10 examples, no deadline) unless the command
line names another (`--hypothesis-profile=sphere-jax-thorough` for 300), and gives fixtures:

  so3_strategies   the `sphere_jax.testing.strategies` module (hypothesis strategies)
  so3_rotations    (8, 3, 3) float64 Haar-uniform rotations, the same in every run
  so3_grid_symmetries   `grid_symmetries` itself, to call on a fork's grid
"""

import pytest

from sphere_jax.testing import so3, strategies, symmetries

DEFAULT_PROFILE = "sphere-jax-ci"


def pytest_configure(config):
  chosen = config.getoption("--hypothesis-profile", default=None)
  if chosen is None:
    strategies.settings.load_profile(DEFAULT_PROFILE)


def pytest_report_header(config):
  return f"sphere_jax.testing: hypothesis profile {strategies.settings.get_current_profile_name()}"


@pytest.fixture
def so3_strategies():
  return strategies


@pytest.fixture
def so3_rotations():
  return so3.haar_rotations(8, seed=0)


@pytest.fixture
def so3_grid_symmetries():
  return symmetries.grid_symmetries
