"""Reference for A/B runs (bench/bench_filter.py --ab --ref 2dad96d): lbf.filter.fast as it was at commit 2dad96d.

Not used by lbf. The bilateral kernel of the December round (symmetric pairs in 128 x 320 tiles that
recompute the pairs across their edges, base-e exponentials, fastmath with reassociation); the nlm variant
is run by the current lbf.filter.fast (apply_filter below delegates it). Its docstring from then:

The LBF filter for whole-image CPU inference: numba, parallel over tiles, no torch.

Same filter as lbf.filter.torch_filter (see its docstring), evaluated at every pixel (docs/filter.md,
"Implementations", has the details):

- per centre pixel the products θ_k / max(floor, σ²_iq) (13 of them), so a pair costs one multiply-add
  per feature channel;
- "bilateral" (_filter_bilateral): each pixel pair (p, p + o) is computed once for both centres (the
  squared differences and the colour term are symmetric; θ0, the coefficients and the per-pixel λ are
  the centre's), in a branch-free 512-bit vector loop over packed 64-column scratch rows with the
  exponents in registers; tiles of TILE_H × TILE_W are independent (a pair straddling two tiles is
  computed by both) and a pixel's sums grow in an order fixed by the 64-column chunk grid, so the
  result does not depend on the tiling or the thread count;
- exp(−e) is a polynomial + exponent-bit construction because numba has no vectorised libm exp here;
  neighbours with e >= EXPONENT_CUTOFF get weight 0 (as in the torch version), and a whole offset is
  skipped when θ0·‖Δp‖² alone reaches the cutoff for every pixel of the tile;
- "nlm" variant (its own kernel, _filter_nlm, so the bilateral methods never compile it): for each tile
  and offset the per-pixel colour term is computed on the tile plus a patch-radius margin, then
  box-summed over the patch with running sums (patch pixels outside the image take the nearest border
  value, as in torch).
Memory: a packed copy of the inputs (~35 floats per pixel; nlm: planar and padded copies) plus per-tile
accumulators; nothing scales with r.
"""
from __future__ import annotations


import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from lbf._compile_helper import wait_for
from lbf._parallel import run
from lbf.filter.config import COLOR_VAR_EPS, EXPONENT_CUTOFF, FilterConfig
from lbf.filter_inputs import FEATURE_CHANNELS, FilterInputs, group_slices

#: Tile of the bilateral kernel (rows, columns): a tile recomputes the pairs it shares with the tiles
#: around it (up to radius rows/columns), so tiles are tall and wide; 320 = 1280 / 4 leaves enough tiles
#: to balance two threads on a 640² inference tile.
TILE_H = 128
TILE_W = 320
@intrinsic
def _bits_to_float32(typingctx, x):
    """Reinterpret the low 32 bits of an integer as float32 (used to build 2^n in _exp_neg5)."""
    if not isinstance(x, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        v = args[0]
        if x.bitwidth > 32:
            v = builder.trunc(v, ir.IntType(32))
        return builder.bitcast(v, ir.FloatType())

    return types.float32(x), codegen


@intrinsic
def _prefer_512_bit(typingctx):
    """Mark the calling kernel's LLVM function "prefer-vector-width"="512".

    numba's LLVM target prefers 256-bit vectors on this CPU family, and the process-wide switch
    (NUMBA_CPU_FEATURES) would change every kernel of every package; this function attribute changes
    only the kernel that calls it (a no-op on CPUs without AVX-512). If llvmlite's attribute set ever
    refuses the string, the kernel simply stays 256-bit."""
    def codegen(context, builder, signature, args):
        try:
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        except Exception:  # pragma: no cover - depends on the llvmlite version
            pass
        return context.get_dummy_value()

    return types.none(), codegen


_LOG2E = np.float32(1.4426950408889634)
_LN2 = np.float32(0.6931471805599453)
_ONE = np.float32(1.0)
# degree-5 fit of exp on [−ln2/2, ln2/2] (least squares on Chebyshev nodes, relative error, p(0) = 1)
_E1, _E2, _E3 = np.float32(0.9999995315749742), np.float32(0.4999914088477195), np.float32(0.16668114421940322)
_E4, _E5 = np.float32(0.041898752157665455), np.float32(0.008261532498450642)


_KERNEL_OPTS = dict(fastmath=True, cache=True, nogil=True, error_model="numpy")


# ---------------------------------------------------------------- bilateral: symmetric row-pair kernel

#: Packed per-pixel channels of the bilateral kernel (first axis of ``pk``): features, their per-centre
#: coefficients θ_k/max(floor, σ²), colour, colour variance, θ0, λ, and 1 (0 in scratch columns outside
#: the image: the weight of a pair is multiplied by both partners' value).
_F, _K, _C, _V, _T, _L = 0, FEATURE_CHANNELS, 2 * FEATURE_CHANNELS, 2 * FEATURE_CHANNELS + 3, \
    2 * FEATURE_CHANNELS + 6, 2 * FEATURE_CHANNELS + 7
_M = 2 * FEATURE_CHANNELS + 8
_NCH = 2 * FEATURE_CHANNELS + 9
_HALF = FEATURE_CHANNELS // 2
#: Column chunk of centre pixels (a fixed grid of multiples of CA in image columns, so a pixel's sums run in
#: the same order in every tile and every 64-aligned crop), and the scratch width for its neighbours: a
#: block of up to DXB horizontal offsets. Both are compile-time constants: the flat scratch rows are then
#: addressed as base + constant + 4·k, one pointer per buffer in the vector loop.
CA = 64
DXB = 128
_VEC = 16  # float32 lanes of a 512-bit vector: pair passes cover whole vectors (no scalar remainder)
CB = CA + DXB


@njit(inline="always", fastmath=True, error_model="numpy")
def _exp_neg5(e):
    """exp(−e), e in [−87, 87]: 2^n · p(x), |x| <= ln2/2, p a degree-5 least-squares fit (rel. error 1.1e-7)."""
    t = -e * _LOG2E
    n = np.floor(t + np.float32(0.5))
    x = (t - n) * _LN2
    p = _ONE + x * (_E1 + x * (_E2 + x * (_E3 + x * (_E4 + x * _E5))))
    return p * _bits_to_float32((np.int32(n) + np.int32(127)) << np.int32(23))


@njit(inline="always", fastmath=True, error_model="numpy")
def _pair_pass(ra, rb, aa, ab, n, s2, cutoff):
    """Both directions of n pixel pairs (A = ra[k], B = rb[k]) at one offset: the squared feature and colour
    differences once, then e_A with A's coefficients and e_B with B's, w = exp(−e) (0 from the cutoff on);
    aa += (w_A, w_A·c_B), ab += (w_B, w_B·c_A). ra/aa: flat rows of stride CA, rb/ab: stride CB."""
    zero = np.float32(0.0)
    eps = np.float32(COLOR_VAR_EPS)
    for k in range(n):
        # two partial sums per direction: shorter dependency chains
        ea = ra[_T * CA + k] * s2
        eb = rb[_T * CB + k] * s2
        for q in range(_HALF):
            d = ra[(_F + q) * CA + k] - rb[(_F + q) * CB + k]
            d = d * d
            ea += ra[(_K + q) * CA + k] * d
            eb += rb[(_K + q) * CB + k] * d
        cd = zero
        for c in range(3):
            d = ra[(_C + c) * CA + k] - rb[(_C + c) * CB + k]
            cd += d * d / (eps + ra[(_V + c) * CA + k] + rb[(_V + c) * CB + k])
        ea2 = ra[_L * CA + k] * cd
        eb2 = rb[_L * CB + k] * cd
        for q in range(_HALF, FEATURE_CHANNELS):
            d = ra[(_F + q) * CA + k] - rb[(_F + q) * CB + k]
            d = d * d
            ea2 += ra[(_K + q) * CA + k] * d
            eb2 += rb[(_K + q) * CB + k] * d
        ea += ea2
        eb += eb2
        wa = (_exp_neg5(ea) if ea < cutoff else zero) * rb[_M * CB + k]
        wb = (_exp_neg5(eb) if eb < cutoff else zero) * ra[_M * CA + k]
        aa[k] += wa
        ab[k] += wb
        for c in range(3):
            aa[(1 + c) * CA + k] += wa * rb[(_C + c) * CB + k]
            ab[(1 + c) * CB + k] += wb * ra[(_C + c) * CA + k]


@njit(inline="always", error_model="numpy")
def _tile_box(tile, ntx, tile_h, tile_w, h, w):
    """(y0, x0, y1, x1): rows [y0, y1) and columns [x0, x1) of work item ``tile`` in a row-major grid of
    tile_h × tile_w tiles, ntx per row, over an h × w image (edge tiles are cut at the image)."""
    y0 = (tile // ntx) * tile_h
    x0 = (tile % ntx) * tile_w
    return y0, x0, min(h, y0 + tile_h), min(w, x0 + tile_w)


@njit(**_KERNEL_OPTS)
def _filter_bilateral(start, stop, pk, radius, cutoff, tile_h, tile_w, out):
    """"bilateral" variant, tiles [start, stop) (row-major over the image's tile grid) into out (H, W, 3).

    pk (_NCH, H, W) float32: the packed channels (_F.._L above). Each pixel pair (p, p + o) is visited once
    per tile for o in the half plane (dy > 0, or dy = 0 and dx > 0) and serves both centres: p with
    offset o and p + o with offset −o. A tile computes every pair that has a centre in it (pairs whose
    other centre lies outside are computed again by that tile), so tiles are independent. The order in
    which a pixel's sums grow depends only on its position in the fixed column-chunk grid (multiples of
    CA), not on the tile, so any tiling and any thread count give the same bits."""
    _prefer_512_bit()
    h, w = pk.shape[1], pk.shape[2]
    ntx = (w + tile_w - 1) // tile_w
    zero = np.float32(0.0)
    ra = np.zeros(_NCH * CA, np.float32)
    rb = np.zeros(_NCH * CB, np.float32)
    aa = np.zeros(4 * CA, np.float32)
    ab = np.zeros(4 * CB, np.float32)
    for tile in range(start, stop):
        y0, x0, y1, x1 = _tile_box(tile, ntx, tile_h, tile_w, h, w)
        th, tw = y1 - y0, x1 - x0
        acc = np.empty((4, th, tw), np.float32)
        t0min = np.float32(np.inf)
        for ty in range(th):
            for tx in range(tw):
                acc[0, ty, tx] = np.float32(1.0)  # the centre itself: e = 0, w = 1
                for c in range(3):
                    acc[1 + c, ty, tx] = pk[_C + c, y0 + ty, x0 + tx]
                t0min = min(t0min, pk[_T, y0 + ty, x0 + tx])
        ca_lo = max(0, x0 - radius) // CA          # chunks holding a pair partner of a tile pixel
        ca_hi = (min(w, x1 + radius) - 1) // CA
        # rows y outer, then chunks, then dy: the rows y .. y + radius a chunk pairs with stay in cache
        for y in range(max(0, y0 - radius), y1):
            a_in = y >= y0
            for cb in range(ca_lo, ca_hi + 1):
                c0 = cb * CA
                na = min(CA, w - c0)
                for ch in range(_NCH):
                    src = pk[ch, y, c0:c0 + na]
                    dst = ra[ch * CA:(ch + 1) * CA]
                    for k in range(na):
                        dst[k] = src[k]
                    for k in range(na, CA):
                        dst[k] = zero
                for dy in range(max(0, y0 - y), min(radius, h - 1 - y) + 1):
                    yb = y + dy
                    b_in = yb < y1
                    dx_first = 1 if dy == 0 else -radius
                    for lo in range(dx_first, radius + 1, DXB):
                        hi = min(radius, lo + DXB - 1)
                        boff = c0 + lo                      # rb/ab index = column − boff
                        qlo, qhi = max(0, boff), min(w, c0 + CA + hi)
                        for ch in range(_NCH):
                            src = pk[ch, yb, qlo:qhi]
                            dst = rb[ch * CB:(ch + 1) * CB]
                            for k in range(qlo - boff):
                                dst[k] = zero
                            for k in range(qhi - qlo):
                                dst[qlo - boff + k] = src[k]
                            for k in range(qhi - boff, CB):
                                dst[k] = zero
                        for k in range(4 * CA):
                            aa[k] = zero
                        for k in range(4 * CB):
                            ab[k] = zero
                        for dx in range(lo, hi + 1):
                            s2 = np.float32(dy * dy + dx * dx)
                            if t0min * s2 >= cutoff:
                                continue
                            # first partners p of pairs (p, p + dx) with p or p + dx in the tile and both in the image
                            pa = max(0, -dx, min(x0, x0 - dx), c0)
                            pb = min(w, w - dx, max(x1, x1 - dx), c0 + CA)
                            if pa >= pb:
                                continue
                            # whole vectors: the extra lanes are pairs no tile pixel needs, or outside the image (weight 0)
                            ka = ((pa - c0) // _VEC) * _VEC
                            kn = min(CA, -(-(pb - c0) // _VEC) * _VEC) - ka
                            kb = ka + dx - lo
                            _pair_pass(ra[ka:], rb[kb:], aa[ka:], ab[kb:], kn, s2, cutoff)
                        if a_in:
                            for x in range(max(c0, x0), min(c0 + CA, x1)):
                                for c in range(4):
                                    acc[c, y - y0, x - x0] += aa[c * CA + x - c0]
                        if b_in:
                            for x in range(max(qlo, x0), min(qhi, x1)):
                                for c in range(4):
                                    acc[c, yb - y0, x - x0] += ab[c * CB + x - boff]
        for ty in range(th):
            for tx in range(tw):
                inv = np.float32(1.0) / acc[0, ty, tx]
                for c in range(3):
                    out[y0 + ty, x0 + tx, c] = acc[1 + c, ty, tx] * inv


def _planar(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(a, -1, 0), dtype=np.float32)


def planar_inputs(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig):
    """The kernels' planar float32 inputs: col, cvar (3, H, W), feat, coef (13, H, W), theta0 (H, W).

    coef = θ_group / max(floor, σ²_iq) per centre pixel and feature channel; theta (H, W, K) float32."""
    col, cvar, feat = _planar(inputs.color), _planar(inputs.color_var), _planar(inputs.features)
    if feat.shape[0] != FEATURE_CHANNELS:
        raise ValueError(f"features have {feat.shape[0]} channels, expected {FEATURE_CHANNELS}")
    coef = 1.0 / np.maximum(_planar(inputs.feature_var), np.float32(config.feature_var_floor))
    for g, sl in enumerate(group_slices().values()):
        coef[sl] *= theta[None, :, :, 1 + g]
    return col, cvar, feat, coef.astype(np.float32, copy=False), np.ascontiguousarray(theta[..., 0])


def apply_filter(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig,
                 *, tile: tuple[int, int] | None = None) -> np.ndarray:
    """Filter the whole image: (H, W, 3) float32 from ``inputs`` and per-pixel ``theta`` (H, W, K) float32.

    K = config.num_theta, order channels.THETA_NAMES (+ THETA_NLM_COLOR for the "nlm" variant,
    THETA_COLOR_WEIGHT for "bilateral_color"), all >= 0.
    ``tile`` (rows, columns) of the kernel's work items, None: TILE_H × TILE_W (bilateral; the result
    does not depend on it, bit for bit) or NLM_TILE_H × NLM_TILE_W (nlm).
    Raises ValueError on a shape mismatch, non-finite or negative theta.
    """
    if config.variant == "nlm":  # unchanged kernel: the current one
        from lbf.filter import fast

        return fast.apply_filter(inputs, theta, config, tile=tile)
    h, w = inputs.height, inputs.width
    k = config.num_theta
    wait_for("filter")  # a cold cache's compile helper may be compiling these kernels
    theta = np.asarray(theta)
    if theta.shape != (h, w, k):
        raise ValueError(f"theta has shape {theta.shape}, expected ({h}, {w}, {k}) for the {config.variant!r} variant")
    if not np.isfinite(theta).all():
        raise ValueError("theta holds NaN/Inf")
    if (theta < 0).any():
        # every exponent is then >= 0, which the fast exp and the cutoff rely on (LBFNet outputs are > 0)
        raise ValueError("theta has negative values; the filter parameters must be >= 0")
    theta = theta.astype(np.float32, copy=False)
    col, cvar, feat, coef, theta0 = planar_inputs(inputs, theta, config)
    pk = _pack(col, cvar, feat, coef, theta0, color_coefficients(theta, config))
    del col, cvar, feat, coef, theta0  # the packed copy is all the kernel reads
    return _run_bilateral(pk, config.radius, tile)


def bilateral(col: np.ndarray, cvar: np.ndarray, feat: np.ndarray, coef: np.ndarray, theta0: np.ndarray,
              lam: np.ndarray, radius: int, *, tile: tuple[int, int] | None = None) -> np.ndarray:
    """The "bilateral" filter from planar inputs: (H, W, 3) float32.

    col/cvar (3, H, W), feat/coef (13, H, W) (coef = θ_k / max(floor, σ²_iq) of the centre), theta0 (H, W),
    lam (H, W) the colour coefficient λ of each centre pixel; all float32 (converted otherwise)."""
    return _run_bilateral(_pack(col, cvar, feat, coef, theta0, lam), radius, tile)


def _pack(col, cvar, feat, coef, theta0, lam) -> np.ndarray:
    """(_NCH, H, W) float32: the per-pixel channels of the bilateral kernel (_F.._M)."""
    h, w = theta0.shape
    pk = np.empty((_NCH, h, w), np.float32)
    pk[_F:_F + FEATURE_CHANNELS] = feat
    pk[_K:_K + FEATURE_CHANNELS] = coef
    pk[_C:_C + 3] = col
    pk[_V:_V + 3] = cvar
    pk[_T] = theta0
    pk[_L] = lam
    pk[_M] = 1.0
    return pk


def _run_bilateral(pk: np.ndarray, radius: int, tile: tuple[int, int] | None) -> np.ndarray:
    h, w = pk.shape[1], pk.shape[2]
    tile_h, tile_w = (TILE_H, TILE_W) if tile is None else (int(tile[0]), int(tile[1]))
    tiles = -(-h // tile_h) * -(-w // tile_w)
    out = np.empty((h, w, 3), np.float32)
    run(_filter_bilateral, tiles, pk, int(radius), np.float32(EXPONENT_CUTOFF), tile_h, tile_w, out)
    return out


def color_coefficients(theta: np.ndarray, config: FilterConfig) -> np.ndarray:
    """The bilateral colour coefficient per centre pixel, (H, W) float32 C-contiguous: λ·θ_colour for the
    "bilateral_color" variant (θ_colour = theta[..., 6]), else the constant λ = config.color_coefficient."""
    lam = np.float32(config.color_coefficient)
    if config.variant == "bilateral_color":
        return np.ascontiguousarray(theta[..., 6] * lam, dtype=np.float32)
    return np.full(theta.shape[:2], lam, np.float32)


def pairs(height: int, width: int, radius: int) -> int:
    """Number of (centre, neighbour) pairs the filter evaluates (neighbours inside the image)."""
    def one_axis(n: int) -> int:
        return sum(min(n - 1, i + radius) - max(0, i - radius) + 1 for i in range(n))
    return one_axis(height) * one_axis(width)


__all__ = ["apply_filter", "bilateral", "pairs", "TILE_H", "TILE_W"]
