"""Tests of sphere_jax.geometry.segment_groups against a NumPy loop and the dense padded path
(ball query), and against a float64 NumPy kNN loop whose ties go to the lower index (kNN).

The oracle lists each centre's exact neighbourhood (the first k points in index order with
d^2 < r^2, or the predecessor's (centre, point 0) pair for an empty ball) and counts how often
each pair appears in the padded table of the PointNet++ CUDA ball query.
"""

import functools

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sphere_jax.geometry import pointops, segment_groups


def np_neighbourhoods(points, centres, radius, k):
  """[(neighbours, multiplicities)] per centre, by a plain loop in float64."""
  out = []
  for c in centres:
    hits = [i for i, p in enumerate(points) if ((c - p) ** 2).sum() < radius * radius][:k]
    if not hits:
      out.append(([0], [k]))  # zero-initialised CUDA buffer: k copies of point 0
    else:
      out.append((hits, [k - len(hits) + 1] + [1] * (len(hits) - 1)))
  return out


@functools.partial(jax.jit, static_argnames=("radius", "k"))
def pairs_of(points, centres, radius, k):
  return segment_groups.ball_query_pairs(pointops.pairwise_sq_dists(centres, points), radius, k)


def check_against_oracle(points, centres, radius, k):
  got = pairs_of(jnp.asarray(points, jnp.float32), jnp.asarray(centres, jnp.float32), radius, k)
  centre, neighbour, weight = (np.asarray(a) for a in got)
  s = len(centres)
  oracle = np_neighbourhoods(points, centres, radius, k)
  assert centre.shape == neighbour.shape == weight.shape == (s * k,)
  for j, (want_nb, want_w) in enumerate(oracle):
    rows = slice(j * k, (j + 1) * k)
    used = centre[rows] == j
    assert np.all(centre[rows][~used] == s)  # unused slots: out-of-range id, dropped
    assert np.all(weight[rows][~used] == 0) and np.all(neighbour[rows][~used] == 0)
    np.testing.assert_array_equal(neighbour[rows][used], want_nb)
    np.testing.assert_array_equal(weight[rows][used], want_w)
  np.testing.assert_allclose(weight.sum(), s * k)  # the dense table's row count
  sizes = segment_groups.neighbourhood_sizes(got, s)
  np.testing.assert_array_equal(sizes, [len(nb) for nb, _ in oracle])


# Coordinates on a 1/8 lattice: many exact distance ties and boundary cases (d^2 == r^2 must be
# outside), exact in float32 (dyadic), so the float64 oracle sees the same distances.
lattice = st.integers(0, 5).map(lambda i: i / 8)
clouds = hnp.arrays(np.float64, (24, 3), elements=lattice)
centres_of = hnp.arrays(np.float64, (6, 3), elements=lattice)


@settings(max_examples=25, deadline=None)
@given(points=clouds, centres=centres_of, radius=st.sampled_from([0.125, 0.25, 0.4]))
def test_pairs_match_numpy_loop_on_lattice_clouds(points, centres, radius):
  check_against_oracle(points, centres, radius, 4)


@pytest.mark.parametrize("seed", [0, 1])
def test_pairs_match_numpy_loop_on_random_clouds(seed):
  rng = np.random.default_rng(seed)
  points = rng.uniform(-0.5, 0.5, (200, 3))
  centres = np.concatenate([points[:20], rng.uniform(-1, 1, (10, 3))])  # some far: empty balls
  check_against_oracle(points, centres, 0.2, 8)


def test_empty_and_short_balls_by_hand():
  points = np.array([[0.0, 0, 0], [1, 0, 0], [1.05, 0, 0], [5, 5, 5]])
  centres = np.array([[1.0, 0, 0], [9, 9, 9], [0, 0, 0]])
  got = pairs_of(jnp.asarray(points, jnp.float32), jnp.asarray(centres, jnp.float32), 0.1, 3)
  np.testing.assert_array_equal(got.centre, [0, 0, 3, 1, 3, 3, 2, 3, 3])
  np.testing.assert_array_equal(got.neighbour, [1, 2, 0, 0, 0, 0, 0, 0, 0])
  np.testing.assert_array_equal(got.weight, [2, 1, 0, 3, 0, 0, 3, 0, 0])


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16), radius=st.sampled_from([0.05, 0.15, 0.3]))
def test_segment_max_pool_equals_dense_max_over_padded_table(seed, radius):
  """The law both PointNet++ paths rely on, for any cloud: pooled values are identical."""
  rng = np.random.default_rng(seed)
  points = jnp.asarray(rng.uniform(-0.5, 0.5, (64, 3)), jnp.float32)
  centres = jnp.asarray(rng.uniform(-0.6, 0.6, (16, 3)), jnp.float32)
  values = jnp.asarray(rng.normal(size=(64, 5)), jnp.float32)
  d2 = pointops.pairwise_sq_dists(centres, points)
  dense = jnp.max(pointops.group(values, pointops.ball_query_from_sq_dists(d2, radius, 6)), 1)
  pairs = segment_groups.ball_query_pairs(d2, radius, 6)
  pooled = segment_groups.segment_max_pool(values[pairs.neighbour], pairs, 16)
  assert np.all(np.isfinite(pooled))  # no empty segment: no -inf
  np.testing.assert_array_equal(pooled, dense)


def test_bad_arguments_raise():
  d2 = jnp.zeros((4, 10))
  with pytest.raises(ValueError, match="k=0"):
    segment_groups.ball_query_pairs(d2, 0.1, 0)
  with pytest.raises(ValueError, match="radius"):
    segment_groups.ball_query_pairs(d2, 0.0, 2)
  pairs = segment_groups.ball_query_pairs(d2, 0.1, 2)
  with pytest.raises(ValueError, match=r"P=8, C"):
    segment_groups.segment_max_pool(jnp.zeros((7, 3)), pairs, 4)


# -- k nearest neighbours: the paper's grouping ------------------------------------------------


def np_knn(points, centres, k):
  """Each centre's k nearest points by a float64 loop, in the order (squared distance, index)."""
  out = []
  for c in centres:
    d2 = ((points - c) ** 2).sum(-1)
    out.append(sorted(range(len(points)), key=lambda i: (d2[i], i))[:k])
  return np.array(out)


@functools.partial(jax.jit, static_argnames="k")
def knn_pairs_of(points, centres, k):
  idx = pointops.knn_from_sq_dists(pointops.pairwise_sq_dists(centres, points), k)
  return segment_groups.knn_pairs(idx)


@settings(max_examples=25, deadline=None)
@given(points=clouds, centres=centres_of, k=st.sampled_from([1, 5, 12]))
def test_knn_pairs_match_numpy_loop_ties_by_index(points, centres, k):
  """Lattice clouds repeat points and tie distances all the time: a tie goes to the lower
  index (the loop's order), for every k, so each scale's k nearest are the same set whether
  drawn alone or as a prefix of a larger k."""
  got = knn_pairs_of(jnp.asarray(points, jnp.float32), jnp.asarray(centres, jnp.float32), k)
  want = np_knn(points, centres, k)
  np.testing.assert_array_equal(np.asarray(got.neighbour).reshape(len(centres), k), want)
  np.testing.assert_array_equal(got.centre, np.repeat(np.arange(len(centres)), k))
  np.testing.assert_array_equal(got.weight, np.ones(len(centres) * k))
  np.testing.assert_array_equal(segment_groups.neighbourhood_sizes(got, len(centres)), k)
  larger = knn_pairs_of(jnp.asarray(points, jnp.float32), jnp.asarray(centres, jnp.float32), 16)
  prefix = np.asarray(larger.neighbour).reshape(len(centres), 16)[:, :k]
  np.testing.assert_array_equal(prefix, want)


def test_knn_pairs_by_hand():
  points = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [3, 0, 0]])
  centres = np.array([[0.5, 0, 0], [2.5, 0, 0]])
  got = knn_pairs_of(jnp.asarray(points, jnp.float32), jnp.asarray(centres, jnp.float32), 3)
  # Centre 0: the two copies of itself (index order), then points 0 and 1 tie at 0.25: 0 wins.
  # Centre 1: point 4 at 0.25, point 1 at 2.25, then points 2 and 3 tie at 4: 2 wins.
  np.testing.assert_array_equal(got.neighbour, [2, 3, 0, 4, 1, 2])
  np.testing.assert_array_equal(got.centre, [0, 0, 0, 1, 1, 1])


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16), k=st.sampled_from([1, 6, 16]))
def test_knn_segment_max_pool_equals_dense_max_over_top_k_table(seed, k):
  rng = np.random.default_rng(seed)
  points = jnp.asarray(rng.uniform(-0.5, 0.5, (64, 3)), jnp.float32)
  centres = jnp.asarray(rng.uniform(-0.6, 0.6, (16, 3)), jnp.float32)
  values = jnp.asarray(rng.normal(size=(64, 5)), jnp.float32)
  idx = pointops.knn_from_sq_dists(pointops.pairwise_sq_dists(centres, points), k)
  dense = jnp.max(pointops.group(values, idx), 1)
  pairs = segment_groups.knn_pairs(idx)
  for ordered in (False, True):
    pooled = segment_groups.segment_max_pool(values[pairs.neighbour], pairs, 16,
                                             sorted_centres=ordered)  # fmt: skip
    np.testing.assert_array_equal(pooled, dense)


def test_knn_bad_arguments_raise():
  with pytest.raises(ValueError, match=r"k=11 must be in \[1, N=10\]"):
    pointops.knn_from_sq_dists(jnp.zeros((4, 10)), 11)
  with pytest.raises(ValueError, match=r"`idx` must be \(S, k\)"):
    segment_groups.knn_pairs(jnp.zeros((4,), jnp.int32))
