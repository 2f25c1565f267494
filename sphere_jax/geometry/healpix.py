"""HEALPix pixelisation of the sphere (Gorski et al. 2005) in pure jnp, RING and NESTED orders.

SpherePose bins the normalised point directions into the 12 * nside^2 equal-area HEALPix
cells (paper Sec. 3.2, nside = 8 -> M = 768) and uses the pixel centres as its anchors A.
HEALPix cells are NOT the Voronoi cells of their centres (nearest-centre binning disagrees
for ~9% of directions), so `vec2pix` follows the exact HEALPix algorithm, as in the HEALPix
C++ library that healpy wraps (`vec2pix` -> `loc2pix`, `pix2loc`). It was written from the
algorithm, not copied; healpy is used only as the test oracle.

All functions take `nside` (a power of two in [1, 1024]) and `nest` as static Python values,
work elementwise over any leading shape, and compose with `jax.jit` / `jax.vmap`. Inside,
log2(nside) is passed to the compiled kernel as a traced scalar, so one compilation serves
every nside. Integer math is int32: npix <= 12 * 1024^2 < 2^31, as is every intermediate.

Bit-exactness with healpy in float64 (`jax.enable_x64`). HEALPix decides cell membership
with exact comparisons, so a direction on or within rounding of a cell boundary is binned
by the last bit of a few float operations. We evaluate the same operations in the same
order as the C++ code and stop XLA from changing their rounding: `lax.optimization_barrier`
keeps it from contracting a product and a sum into one FMA, from rewriting `a / 3` as
`a * (1/3)` and from rewriting `1 / sqrt(r)` as `rsqrt(r)` (all three happen on CPU; without
the barriers 35,710 of 876,300 constructed boundary directions disagreed with healpy, with
them none). A divisor goes through its barrier at full shape: a barrier on a scalar still
leaves `x / broadcast(b)`, which jaxlib 0.11.2's XLA (not 0.12's) rewrites as
`x * broadcast(1/b)`, one ulp off and one ring off for 8 boundary directions at nside 1024.
The one operation we cannot pin down is `atan2`: XLA's float64 atan2 differs
from glibc's by one ulp on ~7% of inputs, so a direction within ~1e-16 rad of an azimuthal
cell edge could land in the neighbouring cell (none did among ~300k constructed boundary
directions at random azimuth). Checked on CPU only; GPU kernels use other atan2/sqrt code.
In float32 the answer differs from healpy (float64) only within float32 rounding of a
boundary (a rate below 1e-4, tests/test_healpix.py; docs/performance.md).
"""

import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

MAX_NSIDE = 1024

# Base-face layout (HEALPix C++ `jrll` / `jpll`): the ring of each face's southern vertex
# in units of nside, and the azimuth of its central meridian in units of pi/4.
_FACE_RING = np.array([2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4], np.int32)
_FACE_PHI = np.array([1, 3, 5, 7, 0, 2, 4, 6, 1, 3, 5, 7], np.int32)

_TWO_THIRDS = 2.0 / 3.0
_INV_HALF_PI = 0.6366197723675813430755350534900574  # 2 / pi, as in the C++ code.

_barrier = lax.optimization_barrier


def _order(nside) -> int:
  """Validates `nside` and returns log2(nside)."""
  if isinstance(nside, bool):
    raise ValueError(f"nside must be a power of two in [1, {MAX_NSIDE}], got {nside!r}.")
  try:
    n = operator.index(nside)
  except TypeError:
    raise ValueError(
      f"nside must be a Python int power of two in [1, {MAX_NSIDE}], got {nside!r}."
    ) from None
  if n < 1 or n > MAX_NSIDE or n & (n - 1):
    raise ValueError(f"nside must be a power of two in [1, {MAX_NSIDE}], got {n}.")
  return n.bit_length() - 1


def nside2npix(nside: int) -> int:
  """Number of HEALPix pixels, 12 * nside^2."""
  _order(nside)
  return 12 * int(nside) ** 2


def _spread_bits(v):
  """Interleaves zeros between the low 16 bits of `v`: b3b2b1b0 -> 0b30b20b10b0."""
  v = (v | (v << 8)) & 0x00FF00FF
  v = (v | (v << 4)) & 0x0F0F0F0F
  v = (v | (v << 2)) & 0x33333333
  return (v | (v << 1)) & 0x55555555


def _compact_bits(v):
  """Inverse of `_spread_bits`: keeps the even bits of `v`, packed."""
  v = v & 0x55555555
  v = (v | (v >> 1)) & 0x33333333
  v = (v | (v >> 2)) & 0x0F0F0F0F
  v = (v | (v >> 4)) & 0x00FF00FF
  return (v | (v >> 8)) & 0x0000FFFF


def _xyf2nest(ix, iy, face, order):
  return (face << (2 * order)) + _spread_bits(ix) + (_spread_bits(iy) << 1)


def _trunc_int(v):
  """C++ `I(v)`: truncation toward zero (all our arguments are >= 0)."""
  return v.astype(jnp.int32)


@functools.partial(jax.jit, static_argnums=(2,))
def _vec2pix(xyz, order, nest: bool):
  """vec2pix for validated arguments: xyz (..., 3) float -> (...) int32.

  `order` = log2(nside) is an int32 scalar, traced so that one compiled program serves
  every nside (it is a constant, folded by XLA, inside a caller's jit).
  """
  dtype = xyz.dtype
  n = 1 << order
  npix = 12 * n * n
  c = lambda v: jnp.asarray(v, dtype)
  x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]

  finite = jnp.isfinite(x) & jnp.isfinite(y) & jnp.isfinite(z)
  amax = jnp.maximum(jnp.maximum(jnp.abs(x), jnp.abs(y)), jnp.abs(z))
  zero = amax == 0
  # Rescale by a power of two (exact, and every later step is scale-equivariant bit for
  # bit) so the squares below neither overflow nor underflow for any finite input.
  _, expo = jnp.frexp(jnp.where(finite & ~zero, amax, c(1)))
  x, y, z = jnp.ldexp(x, -expo), jnp.ldexp(y, -expo), jnp.ldexp(z, -expo)
  z = jnp.where(zero, c(1), z)  # Documented: the zero vector is binned as +z.

  # C++ vec2pix: xl = 1/|v|, phi = atan2(y, x), nz = z * xl, sth = sqrt(x^2 + y^2) * xl.
  # Barriers keep the products out of FMAs and 1/sqrt out of rsqrt (module docstring).
  xx, yy, zz = _barrier((x * x, y * y, z * z))
  rho2 = xx + yy
  length = _barrier(jnp.sqrt(rho2 + zz))
  xl = 1 / length
  nz = z * xl
  sth = jnp.sqrt(rho2) * xl
  # C++ safe_atan2: 0 on the z axis. Plain atan2(+-0, -0) is +-pi, which moves a pole
  # direction to another of the four pole pixels.
  phi = jnp.where((x == 0) & (y == 0), c(0), jnp.arctan2(y, x))

  # loc2pix. tt = fmodulo(phi * 2/pi, 4) in [0, 4); |phi * 2/pi| <= 2 so fmod is a no-op.
  za = jnp.abs(nz)
  v = _barrier(phi * c(_INV_HALF_PI))
  v_wrapped = v + c(4)
  tt = jnp.where(v >= 0, v, jnp.where(v_wrapped == 4, c(0), v_wrapped))
  equatorial = za <= c(_TWO_THIRDS)
  north = nz > 0

  # Equatorial belt: indices of the ascending / descending edge lines through the point.
  temp1 = c(n) * (c(0.5) + tt)
  temp2 = _barrier(c(n) * nz * c(0.75))
  jp_eq = _trunc_int(temp1 - temp2)
  jm_eq = _trunc_int(temp1 + temp2)

  # Polar caps. C++ switches to the sin(theta) form above 0.99 for accuracy near the poles.
  # The divisor is broadcast before its barrier, so no `x / broadcast(3)` is left for XLA
  # to turn into `x * (1/3)` (module docstring).
  three = _barrier(jnp.full_like(za, 3))
  cap_scale = jnp.where(
    za > c(0.99),
    c(n) * sth / _barrier(jnp.sqrt((1 + za) / three)),
    c(n) * jnp.sqrt(3 * (1 - za)),
  )

  if not nest:
    nl4 = 4 * n
    ncap = 2 * n * (n - 1)
    # Ring counted from z = 2/3; clipped only against float32 rounding (never in float64).
    ir = jnp.clip(n + 1 + jp_eq - jm_eq, 1, 2 * n + 1)
    kshift = 1 - (ir & 1)
    ip = ((jp_eq + jm_eq - n + kshift + 1 + 2 * nl4) >> 1) & (nl4 - 1)
    pix_eq = ncap + (ir - 1) * nl4 + ip

    tp = tt - jnp.floor(tt)
    jp = _trunc_int(tp * cap_scale)
    jm = _trunc_int((1 - tp) * cap_scale)
    ir = jp + jm + 1  # ring counted from the nearest pole
    ip = jnp.minimum(_trunc_int(tt * ir.astype(dtype)), 4 * ir - 1)
    pix_cap = jnp.where(north, 2 * ir * (ir - 1) + ip, npix - 2 * ir * (ir + 1) + ip)
  else:
    ifp = jp_eq >> order
    ifm = jm_eq >> order
    face = jnp.where(ifp == ifm, ifp | 4, jnp.where(ifp < ifm, ifp, ifm + 8))
    ix = jm_eq & (n - 1)
    iy = n - (jp_eq & (n - 1)) - 1
    pix_eq = _xyf2nest(ix, iy, face, order)

    ntt = jnp.minimum(_trunc_int(tt), 3)
    tp = tt - ntt.astype(dtype)
    jp = jnp.minimum(_trunc_int(tp * cap_scale), n - 1)
    jm = jnp.minimum(_trunc_int((1 - tp) * cap_scale), n - 1)
    pix_cap = jnp.where(
      north, _xyf2nest(n - jm - 1, n - jp - 1, ntt, order), _xyf2nest(jp, jm, ntt + 8, order)
    )

  pix = jnp.where(equatorial, pix_eq, pix_cap)
  return jnp.where(finite, pix, -1).astype(jnp.int32)


def vec2pix(nside: int, xyz, nest: bool = False):
  """Index of the HEALPix pixel containing each direction (healpy's `vec2pix`).

  Args:
    nside: HEALPix resolution, a power of two in [1, 1024] (static).
    xyz: (..., 3) directions; need not be unit length. Computed in xyz's float dtype
      (float64 when x64 is enabled and xyz is float64, else float32).
    nest: NESTED ordering if True, RING (healpy's default) if False (static).

  Returns:
    (...) int32 pixel ids in [0, 12 nside^2). The zero vector (and vectors whose components
    all underflow, e.g. float32 subnormals) is binned as +z, i.e. into the north-pole pixel
    (0 in RING, nside^2 - 1 in NESTED). A direction with a non-finite component gets -1, an
    id that `jax.ops.segment_*` (and `projection.project_to_cells`) drop.
  """
  order = _order(nside)
  xyz = jnp.asarray(xyz)
  if xyz.ndim < 1 or xyz.shape[-1] != 3:
    raise ValueError(f"vec2pix: xyz must have shape (..., 3), got {xyz.shape}.")
  xyz = xyz.astype(jnp.promote_types(xyz.dtype, jnp.float32))
  return _vec2pix(xyz, jnp.int32(order), bool(nest))


def _ring_of_ring_pixel(ipix, order):
  """RING id -> (ring index i from the north pole in [1, 4n-1], half-step azimuth h)."""
  n = 1 << order
  npix = 12 * n * n
  ncap = 2 * n * (n - 1)

  def cap_ring(p):
    # Ring i of a cap holds pixels [2i(i-1), 2i(i+1)): i = floor((1 + sqrt(1 + 2p)) / 2),
    # evaluated in float then corrected by one step either way against rounding.
    i = _trunc_int((1 + jnp.sqrt((1 + 2 * p).astype(jnp.float32))) / 2)
    i = jnp.where(2 * i * (i - 1) > p, i - 1, i)
    return jnp.where(2 * i * (i + 1) <= p, i + 1, i)

  # North cap: pixel j (1-based) of ring i sits at phi = (j - 1/2) pi / (2i), h = 2j - 1.
  last_cap = jnp.maximum(ncap - 1, 0)
  p_north = jnp.clip(ipix, 0, last_cap)
  i_north = cap_ring(p_north)
  h_north = 2 * (p_north - 2 * i_north * (i_north - 1)) + 1

  # Equatorial belt: 4n pixels a ring, phi = (j - 1 + s/2) pi / (2n) with s = 1 on rings
  # i with i - n even (the C++ `fodd`), h = 2(j - 1) + s.
  p_eq = ipix - ncap
  i_eq = (p_eq >> (order + 2)) + n
  j_eq = p_eq & (4 * n - 1)
  h_eq = 2 * j_eq + 1 - ((i_eq + n) & 1)

  # South cap mirrors the north cap: count pixels back from the end.
  p_south = jnp.clip(npix - 1 - ipix, 0, last_cap)
  i_south = cap_ring(p_south)
  j_rev = p_south - 2 * i_south * (i_south - 1)  # 0-based from the ring's last pixel
  h_south = 2 * (4 * i_south - 1 - j_rev) + 1

  in_north = ipix < ncap
  in_south = ipix >= npix - ncap
  iring = jnp.where(in_north, i_north, jnp.where(in_south, 4 * n - i_south, i_eq))
  h = jnp.where(in_north, h_north, jnp.where(in_south, h_south, h_eq))
  return iring, h


def _ring_of_nest_pixel(ipix, order):
  """NESTED id -> (ring index from the north pole, half-step azimuth), C++ pix2loc."""
  n = 1 << order
  face = ipix >> (2 * order)
  in_face = ipix & (n * n - 1)
  ix = _compact_bits(in_face)
  iy = _compact_bits(in_face >> 1)
  face = jnp.clip(face, 0, 11)
  iring = (jnp.asarray(_FACE_RING)[face] << order) - ix - iy - 1
  nr = jnp.where(iring < n, iring, jnp.where(iring > 3 * n, 4 * n - iring, n))
  h = jnp.asarray(_FACE_PHI)[face] * nr + ix - iy
  h = jnp.where(h < 0, h + 8 * nr, h)
  return iring, h


@functools.partial(jax.jit, static_argnums=(2, 3))
def _pix2vec(ipix, order, nest: bool, dtype):
  n = 1 << order
  npix = 12 * n * n
  valid = (ipix >= 0) & (ipix < npix)  # before the int32 cast, which could wrap int64 ids
  safe = jnp.where(valid, ipix, 0).astype(jnp.int32)
  iring, h = (_ring_of_nest_pixel if nest else _ring_of_ring_pixel)(safe, order)

  # Pixels per quadrant on this ring: i in the north cap, 4n - i in the south, n between.
  nr = jnp.where(iring < n, iring, jnp.where(iring > 3 * n, 4 * n - iring, n))
  c = lambda v: jnp.asarray(v, dtype)
  # Caps: 1 - |z| = nr^2 / (3 n^2) computed directly, and sin(theta) = sqrt(t (2 - t)),
  # which stays accurate at the poles where sqrt(1 - z^2) would cancel.
  t = (nr * nr).astype(dtype) / c(3 * n * n)
  z_eq = (2 * n - iring).astype(dtype) * c(2.0) / c(3 * n)
  in_cap = nr < n
  z = jnp.where(in_cap, jnp.where(iring < n, 1 - t, t - 1), z_eq)
  sth = jnp.where(in_cap, jnp.sqrt(t * (2 - t)), jnp.sqrt((1 - z_eq) * (1 + z_eq)))

  # phi = pi h / (4 nr). Reduce to the first quadrant and rotate by exact quarter turns,
  # so float32 cos/sin see an angle in [0, pi/2) (keeps pix2vec within ~3e-7 of healpy).
  quadrant = h // (2 * nr)
  phi_local = (h - quadrant * 2 * nr).astype(dtype) * c(np.pi / 4) / nr.astype(dtype)
  cos_l, sin_l = jnp.cos(phi_local), jnp.sin(phi_local)
  q = quadrant & 3
  cos_phi = jnp.select([q == 0, q == 1, q == 2], [cos_l, -sin_l, -cos_l], sin_l)
  sin_phi = jnp.select([q == 0, q == 1, q == 2], [sin_l, cos_l, -sin_l], -cos_l)
  vec = jnp.stack([sth * cos_phi, sth * sin_phi, z], axis=-1)
  return jnp.where(valid[..., None], vec, c(jnp.nan))


def pix2vec(nside: int, ipix, nest: bool = False, dtype=None):
  """Unit vectors of HEALPix pixel centres (healpy's `pix2vec`, stacked on the last axis).

  Args:
    nside: HEALPix resolution, a power of two in [1, 1024] (static).
    ipix: (...) integer pixel ids in [0, 12 nside^2).
    nest: NESTED ordering if True, RING if False (static).
    dtype: output float dtype; default float64 when x64 is enabled, else float32.

  Returns:
    (..., 3) pixel centres. Raises ValueError for out-of-range ids given as concrete
    arrays; under `jit`, where values cannot be checked, such ids give NaN vectors.
  """
  order = _order(nside)
  ipix_arr = ipix if isinstance(ipix, jax.core.Tracer) else jnp.asarray(ipix)
  if not jnp.issubdtype(ipix_arr.dtype, jnp.integer):
    raise ValueError(f"pix2vec: ipix must be integer, got dtype {ipix_arr.dtype}.")
  if not isinstance(ipix_arr, jax.core.Tracer):
    host = np.asarray(ipix_arr)
    if host.size and (host.min() < 0 or host.max() >= 12 * 4**order):
      raise ValueError(
        f"pix2vec: ipix must lie in [0, {12 * 4**order}) for nside={1 << order}, "
        f"got values in [{host.min()}, {host.max()}]."
      )
  dtype = jnp.dtype(dtype or jax.dtypes.canonicalize_dtype(jnp.float64))
  return _pix2vec(ipix_arr, jnp.int32(order), bool(nest), dtype)


def anchors(nside: int, nest: bool = False, dtype=None):
  """All 12 nside^2 pixel centres in pixel order: (12 nside^2, 3) unit vectors.

  These are SpherePose's anchors A (paper Sec. 3.2); the NOCS target is R_gt^T A.
  """
  return pix2vec(nside, jnp.arange(nside2npix(nside), dtype=jnp.int32), nest, dtype)
