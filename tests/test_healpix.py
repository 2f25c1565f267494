"""Tests for sphere_jax.geometry.healpix against healpy (the oracle, test-only)."""

import healpy
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sphere_jax.geometry import healpix

ALL_NSIDES = tuple(2**k for k in range(11))
F64_EPS = np.finfo(np.float64).eps


def _healpy_vec2pix(nside, xyz, nest):
  xyz = np.asarray(xyz, np.float64)
  return healpy.vec2pix(nside, xyz[..., 0], xyz[..., 1], xyz[..., 2], nest=nest)


def _on_meridian(cx, cy, z):
  rho = np.sqrt(np.maximum(1 - z * z, 0.0))
  norm = np.hypot(cx, cy)
  return np.stack([rho * cx / norm, rho * cy / norm, z], axis=-1)


def _boundary_directions(nside, rng):
  """Directions on HEALPix pixel boundaries, z = +-2/3, the poles, phi = 0 / 2 pi, equator.

  In units tt = 2 phi / pi, equatorial pixels are bounded by the lines
  nside (0.5 + tt) -+ 0.75 nside z = integer, and polar pixels (with tp = tt mod 1 and
  s = nside sqrt(3 (1 - |z|))) by tp s = integer and (1 - tp) s = integer.
  """
  n = nside
  parts = []
  # Meridians whose azimuth atan2 returns exactly: tt in {0, 0.5, ..., 3.5}.
  meridians = [
    (0.0, 1.0, 0.0), (0.5, 1.0, 1.0), (1.0, 0.0, 1.0), (1.5, -1.0, 1.0),
    (2.0, -1.0, 0.0), (2.5, -1.0, -1.0), (3.0, 0.0, -1.0), (3.5, 1.0, -1.0),
  ]  # fmt: skip
  for tt, cx, cy in meridians:
    for sign in (1.0, -1.0):
      k = np.arange(np.ceil(n * tt), np.floor(n * (1 + tt)) + 1)
      z = sign * (n * (0.5 + tt) - k) / (0.75 * n)
      parts.append(_on_meridian(cx, cy, z[np.abs(z) <= 2 / 3]))
    step = 1 if tt % 1 == 0 else 2
    za = 1 - (step * np.arange(n + 1)) ** 2 / (3.0 * n * n)
    za = za[za >= 2 / 3]
    parts += [_on_meridian(cx, cy, za), _on_meridian(cx, cy, -za)]
  # Boundaries at random azimuth: equatorial edge lines and polar tp * s = k.
  phi = rng.uniform(0, 2 * np.pi, 400)
  tt = phi * 2 / np.pi
  z = (n * (0.5 + tt) - np.floor(n * (0.5 + tt))) / (0.75 * n)
  z = np.where(rng.random(z.size) < 0.5, z, -z)
  keep = np.abs(z) <= 2 / 3
  z, phi_eq = z[keep], phi[keep]
  rho = np.sqrt(1 - z * z)
  parts.append(np.stack([rho * np.cos(phi_eq), rho * np.sin(phi_eq), z], -1))
  tp = np.maximum(tt % 1, 0.05)
  za = 1 - (rng.integers(1, n + 1, 400) / tp / n) ** 2 / 3
  za = za[za > 2 / 3]
  phi = phi[: za.size]
  rho = np.sqrt(1 - za * za)
  parts.append(np.stack([rho * np.cos(phi), rho * np.sin(phi), za], -1))
  # z = +-2/3 with exact integer vectors, and z = 2/3 just either side.
  ints = np.array([[1, 2, 2], [2, 1, 2], [-2, 1, 2], [-1, -2, 2], [2, -1, 2], [0, 0, 0]], float)
  ints = ints[:-1]
  parts += [ints, ints * [1, 1, -1], 7 * ints]
  for zc in (2 / 3, np.nextafter(2 / 3, 1), np.nextafter(2 / 3, 0), 2 / 3 + 1e-12, 2 / 3 - 1e-12):
    angles = np.linspace(0, 2 * np.pi, 17)
    for s in (1, -1):
      parts.append(_on_meridian(np.cos(angles), np.sin(angles), s * np.full(17, zc)))
  # Poles with signed zeros, and nearly-polar directions.
  zeros = [(sx * 0.0, sy * 0.0, sz) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1, 3e-5)]
  parts.append(np.array(zeros + [(1e-300, 0, 1), (0, -1e-300, -1), (1e-9, 1e-9, 1)]))
  # phi = 0 (y = +-0), phi = 2 pi and just below, at a few z.
  for z in (0.0, 0.3, -0.5, 0.9, -0.995, 2 / 3):
    rho = np.sqrt(1 - z * z)
    ys = [0.0, -0.0, np.sin(2 * np.pi), -1e-300, -1e-17, -1e-12, -1e-6]
    parts.append(np.array([(rho, y * rho, z) for y in ys] + [(rho, 0.0, z * 1e-3)]))
  # Equator, with signed zero and tiny z.
  angles = np.linspace(0, 2 * np.pi, 4 * n + 1)
  for z in (0.0, -0.0, 1e-300, -1e-17):
    parts.append(np.stack([np.cos(angles), np.sin(angles), np.full_like(angles, z)], -1))
  base = np.concatenate(parts)
  # Nudge every direction by a few ulps in z, to land either side of each boundary.
  nudged = [base * [1, 1, f] for f in (1 + F64_EPS, 1 - F64_EPS, 1 + 4 * F64_EPS, 1 - 4 * F64_EPS)]
  return np.concatenate([base, *nudged])


def test_nside_validation():
  assert [healpix.nside2npix(n) for n in (1, 2, 8, 1024)] == [12, 48, 768, 12 * 1024**2]
  for bad in (0, 3, 12, 2048, -8, True, 8.0, "8", None):
    with pytest.raises(ValueError, match="nside"):
      healpix.vec2pix(bad, jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="nside"):
      healpix.nside2npix(bad)
  with pytest.raises(ValueError, match="xyz"):
    healpix.vec2pix(8, jnp.zeros((4, 2)))
  with pytest.raises(ValueError, match="ipix"):
    healpix.pix2vec(8, np.array([0, 768]))
  with pytest.raises(ValueError, match="ipix"):
    healpix.pix2vec(8, np.array([0.0, 1.0]))


@pytest.mark.parametrize("nest", [False, True])
def test_vec2pix_equals_healpy_float64_every_nside(nest):
  rng = np.random.default_rng(0)
  unit = rng.normal(size=(3000, 3))
  unit /= np.linalg.norm(unit, axis=-1, keepdims=True)
  scaled = rng.normal(size=(1000, 3)) * 10.0 ** rng.uniform(-6, 6, size=(1000, 1))
  with jax.enable_x64(True):
    for nside in ALL_NSIDES:
      edges = _boundary_directions(nside, rng)
      # One fixed shape for every nside (nside is traced inside vec2pix): one compile.
      pad = rng.normal(size=(240_000 - edges.shape[0], 3))
      xyz = np.concatenate([unit, scaled, edges, pad])
      ours = healpix.vec2pix(nside, jnp.asarray(xyz), nest=nest)
      assert ours.dtype == jnp.int32
      bad = np.flatnonzero(np.asarray(ours) != _healpy_vec2pix(nside, xyz, nest))
      assert bad.size == 0, f"nside={nside}: {bad.size} mismatches, e.g. {xyz[bad[:3]]}"


def test_vec2pix_float64_divisions_stay_divisions():
  # A division rewritten as a multiply by the reciprocal rounds differently: jaxlib 0.11.2
  # turned the polar caps' `(1 + za) / 3` into `* (1/3)`, moving boundary directions at
  # nside 1024 one ring, where the healpy comparison above sees it. This checks the compiled
  # program of any XLA version: no jnp division in it became an HLO `multiply`.
  with jax.enable_x64(True):
    xyz = jnp.zeros((8, 3), jnp.float64)
    for nest in (False, True):
      hlo = healpix._vec2pix.lower(xyz, jnp.int32(10), nest).compile().as_text()
      div_ops = [line for line in hlo.splitlines() if 'op_name="jit(_vec2pix)/div"' in line]
      assert any(" divide(" in line for line in div_ops), "no divide in vec2pix: test outdated"
      rewritten = [line.strip() for line in div_ops if " multiply(" in line]
      assert not rewritten, rewritten


def test_vec2pix_float32_disagreement_with_healpy():
  rng = np.random.default_rng(1)
  xyz = rng.normal(size=(100_000, 3)).astype(np.float32)
  rates = {}
  for nside in (1, 2, 4, 8, 16):
    for nest in (False, True):
      ours = np.asarray(healpix.vec2pix(nside, jnp.asarray(xyz), nest=nest))
      # healpy sees the same float32 values, in float64: only our rounding is measured.
      rates[nside, nest] = np.mean(ours != _healpy_vec2pix(nside, xyz, nest))
  print("float32 disagreement rate per (nside, nest):", rates)
  assert max(rates.values()) <= 1e-4, rates


@pytest.mark.parametrize("nest", [False, True])
def test_pix2vec_equals_healpy(nest):
  rng = np.random.default_rng(2)
  size = 12 * 32**2  # one fixed shape (one compile): every pixel up to nside 32
  for nside in (1, 2, 8, 32, 256, 1024):
    npix = 12 * nside**2
    if npix <= size:
      ipix = np.resize(np.arange(npix), size)
    else:  # the polar caps' first and last pixels and a random sample of the rest.
      ipix = np.concatenate(
        [np.arange(3000), npix - 1 - np.arange(3000), rng.integers(0, npix, size - 6000)]
      )
    expected = np.stack(healpy.pix2vec(nside, ipix, nest=nest), axis=-1)
    ours = healpix.pix2vec(nside, ipix, nest=nest)
    assert ours.dtype == jnp.float32 and ours.shape == (ipix.size, 3)
    np.testing.assert_allclose(np.asarray(ours), expected, rtol=0, atol=1e-6)
  with jax.enable_x64(True):
    ipix = np.arange(12 * 64**2)
    ours = healpix.pix2vec(64, ipix, nest=nest)
    assert ours.dtype == jnp.float64
    expected = np.stack(healpy.pix2vec(64, ipix, nest=nest), axis=-1)
    np.testing.assert_allclose(np.asarray(ours), expected, rtol=0, atol=1e-14)


def test_anchors_are_unit_pixel_centres():
  for nest in (False, True):
    a = np.asarray(healpix.anchors(8, nest=nest))
    assert a.shape == (768, 3) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a.astype(np.float64), axis=-1), 1.0, atol=1e-6)
    expected = np.stack(healpy.pix2vec(8, np.arange(768), nest=nest), axis=-1)
    np.testing.assert_allclose(a, expected, atol=1e-6)
  # RING layout (docs/conventions.md#healpix): first pixel at z = 1 - 1/(3 nside^2), phi = pi/4.
  a = np.asarray(healpix.anchors(8))
  np.testing.assert_allclose(a[0, 2], 1 - 1 / 192, atol=1e-7)
  np.testing.assert_allclose(np.arctan2(a[0, 1], a[0, 0]), np.pi / 4, atol=1e-6)


def test_special_inputs_jit_and_vmap():
  xyz = jnp.array([[0.0, 0.0, 0.0], [jnp.nan, 0.0, 1.0], [jnp.inf, 0.0, 0.0], [0.0, 0.0, 5.0]])
  for nest in (False, True):
    pole = _healpy_vec2pix(8, [0.0, 0.0, 1.0], nest)
    ours = np.asarray(healpix.vec2pix(8, xyz, nest=nest))
    np.testing.assert_array_equal(ours, [pole, -1, -1, pole])
  # Out-of-range ids cannot raise under jit: they give NaN.
  vec = jax.jit(lambda p: healpix.pix2vec(8, p))(jnp.array([5, -1, 768]))
  assert np.all(np.isfinite(vec[0])) and np.all(np.isnan(vec[1:]))
  # jit + vmap over a batch equals the flat call.
  rng = np.random.default_rng(3)
  batch = jnp.asarray(rng.normal(size=(4, 50, 3)), jnp.float32)
  f = jax.jit(jax.vmap(lambda v: healpix.vec2pix(8, v, nest=True)))
  np.testing.assert_array_equal(f(batch), _healpy_vec2pix(8, batch, nest=True))


@settings(max_examples=40, deadline=None)
@given(
  hnp.arrays(np.float64, (64, 3), elements=st.floats(-1.0, 1.0, allow_subnormal=False, width=64))
)
def test_vec2pix_equals_healpy_on_hypothesis_directions(xyz):
  # healpy squares the raw components, so tiny vectors underflow there; the pixel of a
  # direction is scale-free, so give healpy the vector scaled by an exact power of two.
  # It has no answer for the zero vector (ours: +z), so compare that to +z.
  amax = np.abs(xyz).max(axis=-1, keepdims=True)
  xyz_ref = np.where(amax > 0, np.ldexp(xyz, -np.frexp(amax)[1]), [0.0, 0.0, 1.0])
  with jax.enable_x64(True):
    for nest in (False, True):
      ours = healpix.vec2pix(8, jnp.asarray(xyz), nest=nest)
      np.testing.assert_array_equal(ours, _healpy_vec2pix(8, xyz_ref, nest))


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(ALL_NSIDES), st.booleans(), st.data())
def test_vec2pix_inverts_pix2vec_float32(nside, nest, data):
  ipix = data.draw(hnp.arrays(np.int32, (128,), elements=st.integers(0, 12 * nside**2 - 1)))
  centres = healpix.pix2vec(nside, ipix, nest=nest)
  np.testing.assert_array_equal(healpix.vec2pix(nside, centres, nest=nest), ipix)
