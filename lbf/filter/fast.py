"""The LBF filter for whole-image CPU inference: numba, parallel over tiles, no torch.

Same filter as lbf.filter.torch_filter (see its docstring), evaluated at every pixel (docs/filter.md,
"Implementations", has the details):

- per centre pixel the products θ_k / max(floor, σ²_iq) (13 of them), so a pair costs one multiply-add
  per feature channel;
- "bilateral" (_filter_bilateral): each pixel pair (p, p + o) is computed once for both centres (the
  squared differences and the colour term are symmetric; θ0, the coefficients and the per-pixel λ are
  the centre's), in a branch-free 512-bit vector loop over packed 64-column scratch rows with the
  exponents in registers; work items are bands of BAND_H rows that compute the pairs whose first partner
  they hold (no pair twice) and keep the sums that reach the rows below them, added in a fixed order
  (_finish_bilateral), so the result does not depend on the thread count;
- its weights are 2^(−e·log2 e) (log2 e folded into the packed coefficients), a polynomial +
  exponent-bit construction because numba has no vectorised libm exp here; neighbours with
  e >= EXPONENT_CUTOFF get weight 0 (as in the torch version, a select), and a whole offset is skipped
  when θ0·‖Δp‖² alone reaches the cutoff for every pixel of the band and the rows it reaches;
- "nlm" variant (its own kernel, _filter_nlm, so the bilateral methods never compile it): for each tile
  and offset the per-pixel colour term is computed on the tile plus a patch-radius margin, then
  box-summed over the patch with running sums (patch pixels outside the image take the nearest border
  value, as in torch).
Memory: a packed copy of the inputs (~35 floats per pixel; nlm: planar and padded copies) plus the
accumulators (bilateral: 4·(BAND_H + r)/BAND_H floats per pixel; nlm: per tile); nothing else scales with r.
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

#: Tile of the nlm kernel (offset-outer loop: few rows keep a tile's data in L2 across offsets). Its
#: running sums start at the tile's top row, so its bits depend on this grid (fixed: tiled == untiled).
NLM_TILE_H = 8
NLM_TILE_W = 512


@intrinsic
def _bits_to_float32(typingctx, x):
    """Reinterpret the low 32 bits of an integer as float32 (used to build 2^n in the exponentials)."""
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
_C2, _C3, _C4 = np.float32(1 / 2), np.float32(1 / 6), np.float32(1 / 24)
_C5, _C6, _C7 = np.float32(1 / 120), np.float32(1 / 720), np.float32(1 / 5040)
# degree-5 fit of exp on [−ln2/2, ln2/2] (least squares on Chebyshev nodes, relative error, p(0) = 1)
_E1, _E2, _E3 = np.float32(0.9999995315749742), np.float32(0.4999914088477195), np.float32(0.16668114421940322)
_E4, _E5 = np.float32(0.041898752157665455), np.float32(0.008261532498450642)


@njit(inline="always", fastmath=True, error_model="numpy")
def _exp_neg(e):
    """exp(−e) for float32 e in [−87, 87]: 2^n · exp(x), |x| <= ln2/2, degree-7 Taylor polynomial
    (the training kernels, lbf.filter._kernels, and the nlm kernel use this one; the bilateral kernel
    uses _exp2_neg)."""
    t = -e * _LOG2E
    n = np.floor(t + np.float32(0.5))
    x = (t - n) * _LN2
    p = _ONE + x * (_ONE + x * (_C2 + x * (_C3 + x * (_C4 + x * (_C5 + x * (_C6 + x * _C7))))))
    return p * _bits_to_float32((np.int32(n) + np.int32(127)) << np.int32(23))


@njit(cache=True, fastmath=True, error_model="numpy")
def exp_neg_array(e: np.ndarray) -> np.ndarray:
    """Vector of _exp_neg5 (for tests of the approximation)."""
    out = np.empty_like(e)
    for i in range(e.shape[0]):
        out[i] = _exp_neg5(e[i])
    return out


_KERNEL_OPTS = dict(fastmath=True, cache=True, nogil=True, error_model="numpy")
#: The bilateral kernel: fastmath without "reassoc", so LLVM keeps the independent partial sums of the pair
#: loop (with reassoc it folds them into one 14-FMA dependency chain per exponent: 1.16-1.28x slower).
#: Contraction (FMA) and reciprocal estimates (arcp) stay.
_BILATERAL_OPTS = dict(_KERNEL_OPTS, fastmath={"nnan", "ninf", "nsz", "arcp", "contract", "afn"})


# ---------------------------------------------------------------- bilateral: symmetric row-pair kernel

#: Packed per-pixel channels of the bilateral kernel (first axis of ``pk``): features, their per-centre
#: coefficients θ_k/max(floor, σ²)·log2(e), colour, colour variance, θ0·log2(e), λ·log2(e), and the pixel's
#: exponent limit (EXPONENT_CUTOFF·log2(e) in the image, −1 in scratch columns outside it: a pair's weight
#: for centre A is 0 unless A's exponent is below B's limit, so partners outside the image weigh 0).
#: The log2(e) factors make the exponents base-2: w = 2^(−e2), e2 = e·log2(e).
_F, _K, _C, _V, _T, _L = 0, FEATURE_CHANNELS, 2 * FEATURE_CHANNELS, 2 * FEATURE_CHANNELS + 3, \
    2 * FEATURE_CHANNELS + 6, 2 * FEATURE_CHANNELS + 7
_M = 2 * FEATURE_CHANNELS + 8
_NCH = 2 * FEATURE_CHANNELS + 9
_HALF = FEATURE_CHANNELS // 2
#: Column chunk of first partners (a fixed grid of multiples of CA in image columns, so a pixel's sums run in
#: the same order in every 64-aligned crop), and the scratch width for their partners: a block of up to DXB
#: horizontal offsets. Both are compile-time constants: the flat scratch rows are then addressed as
#: base + constant + 4·k, one pointer per buffer in the vector loop.
CA = 64
DXB = 128
_VEC = 16  # float32 lanes of a 512-bit vector: pair passes cover whole vectors (no scalar remainder)
CB = CA + DXB
#: Rows of a work item of the bilateral kernel (a fixed grid anchored at row 0: the bits depend on it, not
#: on the thread count; a divisor of lbf.inference.method.TILE_ALIGN, so aligned crops see the same grid).
BAND_H = 32

_CUTOFF2 = np.float32(EXPONENT_CUTOFF * 1.4426950408889634)
# degree-5 fit of 2^x on [−1/2, 1/2] (weighted least squares toward minimax relative error, p(0) = 1):
# relative error 1.9e-7 in float32
_P1, _P2, _P3 = np.float32(0.6931469775964907), np.float32(0.24022242083573678), np.float32(0.05550733747094849)
_P4, _P5 = np.float32(0.009671512722291178), np.float32(0.0013264726041151095)
_EXP_ONE_BITS = np.float32(127 * 2 ** 23)
_EXP_STEP = np.float32(2 ** 23)


@njit(inline="always", fastmath=True, error_model="numpy")
def _exp_neg5(e):
    """exp(−e), e in [−87, 87]: 2^n · p(x), |x| <= ln2/2, p a degree-5 least-squares fit (rel. error 1.1e-7).
    The December round's bilateral kernel used it; now only exp_neg_array (its accuracy test) does."""
    t = -e * _LOG2E
    n = np.floor(t + np.float32(0.5))
    x = (t - n) * _LN2
    p = _ONE + x * (_E1 + x * (_E2 + x * (_E3 + x * (_E4 + x * _E5))))
    return p * _bits_to_float32((np.int32(n) + np.int32(127)) << np.int32(23))


@njit(inline="always", fastmath=True, error_model="numpy")
def _exp2_neg(e):
    """2^(−e) for float32 e in [0, 126]: 2^(−n) · p(n − e), n = e rounded, p the degree-5 fit above; 2^(−n)
    from exponent bits, (127 − n)·2^23 computed exactly in float32 (one multiply-add) and converted."""
    n = np.floor(e + np.float32(0.5))
    x = n - e
    p = _ONE + x * (_P1 + x * (_P2 + x * (_P3 + x * (_P4 + x * _P5))))
    return p * _bits_to_float32(np.int32(_EXP_ONE_BITS - n * _EXP_STEP))


@njit(cache=True, fastmath=True, error_model="numpy")
def exp2_neg_array(e: np.ndarray) -> np.ndarray:
    """Vector of _exp2_neg (for tests of the approximation)."""
    out = np.empty_like(e)
    for i in range(e.shape[0]):
        out[i] = _exp2_neg(e[i])
    return out


@njit(inline="always", fastmath=True, error_model="numpy")
def _pair_pass(ra, rb, aa, ab, n, s2):
    """Both directions of n pixel pairs (A = ra[k], B = rb[k]) at one offset: the squared feature and colour
    differences once, then e_A with A's coefficients and e_B with B's (base 2), w = 2^(−e) if e is below the
    partner's limit, else 0; aa += (w_A, w_A·c_B), ab += (w_B, w_B·c_A). ra/aa: flat rows of stride CA,
    rb/ab: stride CB. No branch per pair: the limit is a select."""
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
        wa = _exp2_neg(ea)
        wb = _exp2_neg(eb)
        wa = wa if ea < rb[_M * CB + k] else zero
        wb = wb if eb < ra[_M * CA + k] else zero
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


@njit(inline="always", error_model="numpy")
def _aligned(n):
    """A zeroed float32 array of n elements whose data starts at a multiple of 64 bytes (whole cache lines
    for the vector loads of the first partners)."""
    buf = np.zeros(n + 16, np.float32)
    off = ((64 - buf.ctypes.data % 64) % 64) // 4
    return buf[off:off + n]


@njit(inline="always", error_model="numpy")
def _copy_row(dst, stride, pk, y, x0, n):
    """dst[ch·stride + k] = pk[ch, y, x0 + k] for k < n (0 outside the image, limit −1 there)."""
    w = pk.shape[2]
    zero = np.float32(0.0)
    qlo, qhi = max(0, x0), min(w, x0 + n)
    for ch in range(_NCH):
        fill = np.float32(-1.0) if ch == _M else zero
        d = dst[ch * stride:ch * stride + n]
        for k in range(min(n, qlo - x0)):
            d[k] = fill
        if qhi > qlo:
            src = pk[ch, y, qlo:qhi]
            for k in range(qhi - qlo):
                d[qlo - x0 + k] = src[k]
        for k in range(max(0, qhi - x0), n):
            d[k] = fill


@njit(inline="always", error_model="numpy")
def _flush(acc, row, src, stride, x0, n, w):
    """acc[c, row, x0 + k] += src[c·stride + k] for the image columns among x0 .. x0 + n."""
    for c in range(4):
        for x in range(max(0, x0), min(w, x0 + n)):
            acc[c, row, x] += src[c * stride + x - x0]


@njit(**_BILATERAL_OPTS)
def _filter_bilateral(start, stop, pk, radius, band_h, cutoff, accs):
    """"bilateral" variant, sums of bands [start, stop) of band_h rows into accs (bands, 4, band_h + radius, W).

    pk (_NCH, H, W) float32: the packed channels (_F.._M above). A band computes each pixel pair (p, p + o)
    whose first partner p lies in its rows, once, for o in the half plane (dy > 0, or dy = 0 and dx > 0):
    it serves both centres, p with offset o and p + o with offset −o. accs[b, :, i] is row y0 + i of band b:
    (Σw, Σw·c) of its own rows (i < band_h, starting at the centre's (1, c)), then the partial sums of the
    radius rows below that the band's pairs reach (_finish_bilateral adds them in a fixed order).
    Per band: 64-column chunks of first partners, then rows y, dy and dx; the partner rows y .. y + radius
    of a chunk are a ring of packed scratch rows (each row copied once per chunk), with their sums next to
    them (flushed when the row leaves the ring)."""
    _prefer_512_bit()
    h, w = pk.shape[1], pk.shape[2]
    r = radius
    nring = r + 1
    zero = np.float32(0.0)
    ra = _aligned(_NCH * CA)
    aa = _aligned(4 * CA)
    ring = _aligned(nring * _NCH * CB)
    abr = _aligned(nring * 4 * CB)
    slot_row = np.empty(nring, np.int64)
    nchunk = (w + CA - 1) // CA
    nblk = (2 * r + DXB) // DXB
    for band in range(start, stop):
        y0 = band * band_h
        y1 = min(h, y0 + band_h)
        ye = min(h, y1 + r)  # rows that receive sums from this band
        acc = accs[band]
        for i in range(acc.shape[1]):
            for x in range(w):
                own = i < y1 - y0
                acc[0, i, x] = np.float32(1.0) if own else zero  # the centre itself: e = 0, w = 1
                for c in range(3):
                    acc[1 + c, i, x] = pk[_C + c, y0 + i, x] if own else zero
        t0min = np.float32(np.inf)
        for y in range(y0, ye):
            for x in range(w):
                t0min = min(t0min, pk[_T, y, x])
        for blk in range(nblk):
            lo = -r + blk * DXB
            hi = min(r, lo + DXB - 1)
            for cb in range(nchunk):
                c0 = cb * CA
                boff = c0 + lo  # ring/abr index = column − boff
                for s in range(nring):
                    slot_row[s] = -1
                for y in range(y0, y1):
                    # the ring holds rows y .. y + r: bring in the missing ones (the slot's previous row,
                    # y − 1 or older, has all its pairs with this band's rows and leaves)
                    for yb in range(y, min(h, y + r + 1)):
                        s = yb % nring
                        if slot_row[s] == yb:
                            continue
                        if slot_row[s] >= 0:
                            _flush(acc, slot_row[s] - y0, abr[s * 4 * CB:], CB, boff, CB, w)
                        _copy_row(ring[s * _NCH * CB:(s + 1) * _NCH * CB], CB, pk, yb, boff, CB)
                        ab = abr[s * 4 * CB:(s + 1) * 4 * CB]
                        for k in range(4 * CB):
                            ab[k] = zero
                        slot_row[s] = yb
                    _copy_row(ra, CA, pk, y, c0, CA)
                    for k in range(4 * CA):
                        aa[k] = zero
                    for dy in range(0, min(r, h - 1 - y) + 1):
                        s = (y + dy) % nring
                        rb = ring[s * _NCH * CB:(s + 1) * _NCH * CB]
                        ab = abr[s * 4 * CB:(s + 1) * 4 * CB]
                        for dx in range(max(lo, 1) if dy == 0 else lo, hi + 1):
                            s2 = np.float32(dy * dy + dx * dx)
                            if t0min * s2 >= cutoff:
                                continue
                            # first partners p of pairs (p, p + dx) in this chunk with both in the image
                            pa = max(0, -dx, c0)
                            pb = min(w, w - dx, c0 + CA)
                            if pa >= pb:
                                continue
                            # whole vectors: the extra lanes have a partner outside the image (weight 0)
                            ka = ((pa - c0) // _VEC) * _VEC
                            kn = min(CA, -(-(pb - c0) // _VEC) * _VEC) - ka
                            kb = ka + dx - lo
                            _pair_pass(ra[ka:], rb[kb:], aa[ka:], ab[kb:], kn, s2)
                    _flush(acc, y - y0, aa, CA, c0, CA, w)
                for s in range(nring):
                    if slot_row[s] >= 0:
                        _flush(acc, slot_row[s] - y0, abr[s * 4 * CB:], CB, boff, CB, w)


@njit(**_KERNEL_OPTS)
def _finish_bilateral(start, stop, accs, band_h, radius, out):
    """out rows of bands [start, stop): a band's own sums plus the partial sums the bands above it left in
    their extra rows, in the fixed order band − 1, band − 2, ..., then out = Σw·c / Σw."""
    h, w = out.shape[0], out.shape[1]
    s = np.empty(4, np.float32)
    for band in range(start, stop):
        y0 = band * band_h
        for y in range(y0, min(h, y0 + band_h)):
            for x in range(w):
                for c in range(4):
                    s[c] = accs[band, c, y - y0, x]
                j = band - 1
                while j >= 0 and y - j * band_h < band_h + radius:
                    for c in range(4):
                        s[c] += accs[j, c, y - j * band_h, x]
                    j -= 1
                inv = np.float32(1.0) / s[0]
                for c in range(3):
                    out[y, x, c] = s[1 + c] * inv


# ---------------------------------------------------------------- mean sample positions: direct per-pixel sums

@njit(**_KERNEL_OPTS)
def _filter_direct(start, stop, col, cvar, feat, coef, theta0, lam, off, radius, cutoff, out):
    """The bilateral variants with the "mean_position" spatial term, rows [start, stop) of out (H, W, 3).

    Every centre sums its own window (no pair symmetry: the spatial term ‖(j − i) + o_j − o_i‖², o the screen
    offsets off (2, H, W), is symmetric, but this path is kept plain): e = θ0·s² + Σ_q coef_q·(f_iq − f_jq)²
    + λ_i·Σ_c (c_ic − c_jc)² / (ε + σ²_ic + σ²_jc), w = exp(−e) below ``cutoff``, else 0; sums in float64.
    col/cvar (3, H, W), feat/coef (13, H, W), theta0/lam (H, W), all float32."""
    h, w = col.shape[1], col.shape[2]
    nq = feat.shape[0]
    eps = np.float32(COLOR_VAR_EPS)
    for y in range(start, stop):
        for x in range(w):
            oxi, oyi = off[0, y, x], off[1, y, x]
            t0, li = theta0[y, x], lam[y, x]
            den = 0.0
            s0 = 0.0
            s1 = 0.0
            s2c = 0.0
            for yj in range(max(0, y - radius), min(h, y + radius + 1)):
                for xj in range(max(0, x - radius), min(w, x + radius + 1)):
                    ddx = np.float32(xj - x) + (off[0, yj, xj] - oxi)
                    ddy = np.float32(yj - y) + (off[1, yj, xj] - oyi)
                    e = t0 * (ddx * ddx + ddy * ddy)
                    for q in range(nq):
                        d = feat[q, y, x] - feat[q, yj, xj]
                        e += coef[q, y, x] * d * d
                    cd = np.float32(0.0)
                    for c in range(3):
                        d = col[c, y, x] - col[c, yj, xj]
                        cd += d * d / (eps + cvar[c, y, x] + cvar[c, yj, xj])
                    e += li * cd
                    if e < cutoff:
                        wgt = np.float64(_exp_neg(e))
                        den += wgt
                        s0 += wgt * col[0, yj, xj]
                        s1 += wgt * col[1, yj, xj]
                        s2c += wgt * col[2, yj, xj]
            out[y, x, 0] = s0 / den
            out[y, x, 1] = s1 / den
            out[y, x, 2] = s2c / den


# ---------------------------------------------------------------- nlm: per tile and offset

@njit(**_KERNEL_OPTS)
def _spatial_feature_term(e, theta0, feat, coef, s2, y, yj, xa, xb, ja, jb):
    """e[:xb-xa] = θ0·‖Δp‖² + Σ_q coef_q·(f_iq − f_jq)² for row y against row yj (shared by both variants)."""
    n = xb - xa
    # 1-D views indexed from 0 so LLVM sees non-negative, contiguous accesses and vectorises
    t0 = theta0[y, xa:xb]
    for k in range(n):
        e[k] = t0[k] * s2
    for q in range(feat.shape[0]):
        fi = feat[q, y, xa:xb]
        fj = feat[q, yj, ja:jb]
        cq = coef[q, y, xa:xb]
        for k in range(n):
            d = fi[k] - fj[k]
            e[k] += cq[k] * d * d


@njit(**_KERNEL_OPTS)
def _accumulate(e, col, acc, den, cutoff, ty, yj, xa, xb, ja, jb, x0):
    """den/acc of tile row ty += w, w·c_j with w = exp(−e) (0 from the cutoff on), for row yj of col."""
    n = xb - xa
    zero = np.float32(0.0)
    dn = den[ty, xa - x0:xb - x0]
    a0 = acc[0, ty, xa - x0:xb - x0]
    a1 = acc[1, ty, xa - x0:xb - x0]
    a2 = acc[2, ty, xa - x0:xb - x0]
    c0 = col[0, yj, ja:jb]
    c1 = col[1, yj, ja:jb]
    c2 = col[2, yj, ja:jb]
    for k in range(n):
        ex = e[k]
        wgt = _exp_neg(ex) if ex < cutoff else zero
        dn[k] += wgt
        a0[k] += wgt * c0[k]
        a1[k] += wgt * c1[k]
        a2[k] += wgt * c2[k]


@njit(**_KERNEL_OPTS)
def _normalise(acc, den, y0, x0, out):
    """out[y0 + ty, x0 + tx, c] = acc[c, ty, tx] / den[ty, tx] over the tile."""
    th, tw = den.shape
    for ty in range(th):
        for tx in range(tw):
            inv = np.float32(1.0) / den[ty, tx]
            for c in range(3):
                out[y0 + ty, x0 + tx, c] = acc[c, ty, tx] * inv


@njit(**_KERNEL_OPTS)
def _filter_nlm(start, stop, col, feat, coef, theta0, theta_nlm, col_pad, var_pad, pad,
                radius, patch_r, cutoff, tile_h, tile_w, out):
    """"nlm" variant, tiles [start, stop) (row-major over the image's tile grid) into out.

    col (3,H,W), feat/coef (13,H,W), theta0/theta_nlm (H,W), col_pad/var_pad (3,H+2pad,W+2pad)
    replicate-padded copies, out (H,W,3). All float32."""
    h, w = col.shape[1], col.shape[2]
    ntx = (w + tile_w - 1) // tile_w
    eps = np.float32(COLOR_VAR_EPS)
    zero = np.float32(0.0)
    npatch = np.float32((2 * patch_r + 1) * (2 * patch_r + 1) * 3)
    for tile in range(start, stop):
        y0, x0, y1, x1 = _tile_box(tile, ntx, tile_h, tile_w, h, w)
        th, tw = y1 - y0, x1 - x0
        acc = np.zeros((3, th, tw), np.float32)
        den = np.zeros((th, tw), np.float32)
        e = np.empty(tw, np.float32)
        gh, gw = th + 2 * patch_r, tw + 2 * patch_r
        g = np.empty((gh, gw), np.float32)
        rows = np.empty((th, gw), np.float32)
        pdist = np.empty((th, tw), np.float32)
        t0min = np.float32(np.inf)
        for y in range(y0, y1):
            for x in range(x0, x1):
                t0min = min(t0min, theta0[y, x])
        for dy in range(-radius, radius + 1):
            ya = max(y0, -dy)
            yb = min(y1, h - dy)
            if ya >= yb:
                continue
            for dx in range(-radius, radius + 1):
                xa = max(x0, -dx)
                xb = min(x1, w - dx)
                if xa >= xb:
                    continue
                s2 = np.float32(dy * dy + dx * dx)
                if t0min * s2 >= cutoff:
                    continue
                # colour term g(a, a+o) per position a of the tile + patch margin (padded coords)
                ax0 = x0 - patch_r + pad
                for gy in range(gh):
                    ay = y0 - patch_r + gy + pad
                    grow = g[gy]
                    for k in range(gw):
                        grow[k] = zero
                    for c in range(3):
                        ua = col_pad[c, ay, ax0:ax0 + gw]
                        ub = col_pad[c, ay + dy, ax0 + dx:ax0 + dx + gw]
                        va = var_pad[c, ay, ax0:ax0 + gw]
                        vb = var_pad[c, ay + dy, ax0 + dx:ax0 + dx + gw]
                        for k in range(gw):
                            d = ua[k] - ub[k]
                            grow[k] += (d * d - (va[k] + min(va[k], vb[k]))) / (eps + va[k] + vb[k])
                # patch sums: running sums down the columns, then 2·patch_r+1 shifted adds along rows
                for k in range(gw):
                    rows[0, k] = zero
                for gy in range(2 * patch_r + 1):
                    for k in range(gw):
                        rows[0, k] += g[gy, k]
                for ty in range(1, th):
                    r_prev = rows[ty - 1]
                    r_cur = rows[ty]
                    g_in = g[ty + 2 * patch_r]
                    g_out = g[ty - 1]
                    for k in range(gw):
                        r_cur[k] = r_prev[k] + g_in[k] - g_out[k]
                for ty in range(th):
                    prow = pdist[ty]
                    for k in range(tw):
                        prow[k] = zero
                    for sx in range(2 * patch_r + 1):
                        rsh = rows[ty, sx:sx + tw]
                        for k in range(tw):
                            prow[k] += rsh[k]
                n = xb - xa
                ja, jb = xa + dx, xb + dx
                for y in range(ya, yb):
                    yj = y + dy
                    ty = y - y0
                    _spatial_feature_term(e, theta0, feat, coef, s2, y, yj, xa, xb, ja, jb)
                    tn = theta_nlm[y, xa:xb]
                    pr = pdist[ty, xa - x0:xb - x0]
                    for k in range(n):
                        e[k] += tn[k] * max(zero, pr[k] / npatch)
                    _accumulate(e, col, acc, den, cutoff, ty, yj, xa, xb, ja, jb, x0)
        _normalise(acc, den, y0, x0, out)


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
    ``tile`` (rows, columns) of the nlm kernel's work items, None: NLM_TILE_H × NLM_TILE_W; no effect on
    the bilateral variants (their work items are bands of BAND_H rows; the result does not depend on the
    thread count, bit for bit).
    Raises ValueError on a shape mismatch, non-finite or negative theta.
    """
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
    if config.variant == "nlm":
        tile_h, tile_w = (NLM_TILE_H, NLM_TILE_W) if tile is None else (int(tile[0]), int(tile[1]))
        pad = config.radius + config.nlm_patch_radius
        col_pad = np.pad(col, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
        var_pad = np.pad(cvar, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
        theta_nlm = np.ascontiguousarray(theta[..., 6])
        out = np.empty((h, w, 3), np.float32)
        run(_filter_nlm, -(-h // tile_h) * -(-w // tile_w), col, feat, coef, theta0, theta_nlm, col_pad, var_pad,
            pad, config.radius, config.nlm_patch_radius, np.float32(config.exponent_cutoff), tile_h, tile_w, out)
        return out
    lam = color_coefficients(theta, config)
    if config.spatial == "mean_position":
        if inputs.screen_offset is None:
            raise ValueError("spatial 'mean_position' needs FilterInputs.screen_offset (the buffers' screen feature)")
        out = np.empty((h, w, 3), np.float32)
        run(_filter_direct, h, col, cvar, feat, coef, theta0, lam, _planar(inputs.screen_offset), config.radius,
            np.float32(config.exponent_cutoff), out)
        return out
    pk = _pack(col, cvar, feat, coef, theta0, lam, config.exponent_cutoff)
    del col, cvar, feat, coef, theta0  # the packed copy is all the kernel reads
    return _run_bilateral(pk, config.radius, cutoff=config.exponent_cutoff)


def bilateral(col: np.ndarray, cvar: np.ndarray, feat: np.ndarray, coef: np.ndarray, theta0: np.ndarray,
              lam: np.ndarray, radius: int, *, tile: tuple[int, int] | None = None,
              band_h: int = BAND_H) -> np.ndarray:
    """The "bilateral" filter from planar inputs: (H, W, 3) float32.

    col/cvar (3, H, W), feat/coef (13, H, W) (coef = θ_k / max(floor, σ²_iq) of the centre), theta0 (H, W),
    lam (H, W) the colour coefficient λ of each centre pixel; all float32 (converted otherwise).
    ``tile`` is accepted for symmetry with apply_filter and has no effect (work items are bands of
    ``band_h`` rows; the result depends on band_h, not on the thread count)."""
    return _run_bilateral(_pack(col, cvar, feat, coef, theta0, lam), radius, band_h)


_LOG2E64 = 1.4426950408889634


def _cutoff2(cutoff: float) -> np.float32:
    """The exponent cutoff in the base-2 exponents of the bilateral kernel."""
    return _CUTOFF2 if cutoff == EXPONENT_CUTOFF else np.float32(cutoff * _LOG2E64)


def _pack(col, cvar, feat, coef, theta0, lam, cutoff: float = EXPONENT_CUTOFF) -> np.ndarray:
    """(_NCH, H, W) float32: the per-pixel channels of the bilateral kernel (_F.._M), the exponent factors
    times log2(e); ``cutoff`` the exponent cutoff (FilterConfig.exponent_cutoff)."""
    h, w = theta0.shape
    pk = np.empty((_NCH, h, w), np.float32)
    pk[_F:_F + FEATURE_CHANNELS] = feat
    np.multiply(coef, np.float32(_LOG2E64), out=pk[_K:_K + FEATURE_CHANNELS], casting="unsafe")
    pk[_C:_C + 3] = col
    pk[_V:_V + 3] = cvar
    np.multiply(theta0, np.float32(_LOG2E64), out=pk[_T], casting="unsafe")
    np.multiply(lam, np.float32(_LOG2E64), out=pk[_L], casting="unsafe")
    pk[_M] = _cutoff2(cutoff)
    return pk


def _run_bilateral(pk: np.ndarray, radius: int, band_h: int = BAND_H, cutoff: float = EXPONENT_CUTOFF) -> np.ndarray:
    h, w = pk.shape[1], pk.shape[2]
    radius, band_h = int(radius), int(band_h)
    if band_h < 1:
        raise ValueError(f"band height must be >= 1, got {band_h}")
    bands = -(-h // band_h)
    # rows band_h .. band_h + radius of a band's sums: the partial sums of the rows below it
    accs = np.empty((bands, 4, min(band_h + radius, h), w), np.float32)
    out = np.empty((h, w, 3), np.float32)
    run(_filter_bilateral, bands, pk, radius, band_h, _cutoff2(cutoff), accs)
    run(_finish_bilateral, bands, accs, band_h, radius, out)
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


__all__ = ["apply_filter", "bilateral", "planar_inputs", "pairs", "exp_neg_array", "exp2_neg_array", "BAND_H",
           "NLM_TILE_H", "NLM_TILE_W"]
