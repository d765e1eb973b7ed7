"""The LBF filter for whole-image CPU inference: numba, parallel over tiles, no torch.

Same filter as lbf.filter.torch_filter (see its docstring), evaluated at every pixel (docs/filter.md,
"Implementations", has the details):

- per centre pixel the products θ_k / max(floor, σ²_iq) (13 of them), so a pair costs one multiply-add
  per feature channel;
- "bilateral" (_filter_bilateral): each pixel pair (p, p + o) is computed once for both centres (the
  squared differences and the colour term are symmetric; θ0, the coefficients and the per-pixel λ are
  the centre's), in branch-free 512-bit vector code over packed 64-column scratch rows with the
  exponents in registers, two partner rows (offsets dy, dy + 1) per pass so that the first partners'
  channels are loaded once for both (_pair_block2: the vector code written out as an LLVM intrinsic,
  which LLVM's loop vectoriser does not produce from a numba loop); work items are bands of BAND_H rows
  that compute the pairs whose first partner they hold (no pair twice) and keep the sums that reach the
  rows below them, added in a fixed order (_finish_bilateral), so the result does not depend on the
  thread count; with ``scales`` (apply_filter_scales, for lbf-select) the same pass also sums the weights
  2^(−s·e) of each exponent scale s, from the one exponent per pair;
- its weights are 2^(−e·log2 e) (log2 e folded into the packed coefficients), a polynomial +
  exponent-bit construction because numba has no vectorised libm exp here; neighbours with
  e >= EXPONENT_CUTOFF get weight 0 (as in the torch version, a select), and a whole offset is skipped
  when θ0·‖Δp‖² alone reaches the cutoff for every pixel of the band and the rows it reaches;
- "nlm" variant (its own kernel, _filter_nlm, so the bilateral methods never compile it): the same bands,
  symmetric pairs, packed scratch rows, 512-bit pair loop and base-2 weights, with the colour term a patch
  distance: per band, 256-column superchunk and offset, the per-position colour term of both directions on
  the band plus the patch margin, running sums down the columns (started at the band's top row) and a
  horizontal patch sum give a table row of distances for all first partners of a band row, which its pair
  passes read (patch pixels outside the image take the nearest border value, as in torch).
Memory: a packed copy of the inputs (~35 floats per pixel; nlm: 32, plus the planar colour and variance) plus
the accumulators (4·(BAND_H + r)/BAND_H floats per pixel); nothing else scales with r.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from lbf._compile_helper import wait_for
from lbf._parallel import run
from lbf.filter.blend import blend, without_blend
from lbf.filter.color_guard import guard_color, guarded_theta
from lbf.filter.config import COLOR_VAR_EPS, EXPONENT_CUTOFF, FilterConfig, distance_color
from lbf.filter.demodulation import demodulated
from lbf.filter_inputs import FEATURE_CHANNELS, FilterInputs, group_slices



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
# degree-5 fit of exp on [−ln2/2, ln2/2] (least squares on Chebyshev nodes, relative error, p(0) = 1)
_E1, _E2, _E3 = np.float32(0.9999995315749742), np.float32(0.4999914088477195), np.float32(0.16668114421940322)
_E4, _E5 = np.float32(0.041898752157665455), np.float32(0.008261532498450642)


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
#: coefficients θ_k/max(floor, σ²)·log2(e), colour (the value averaged), the colour term's variance,
#: θ0·log2(e), λ·log2(e), the pixel's exponent limit (EXPONENT_CUTOFF·log2(e) in the image, −1 in scratch
#: columns outside it: a pair's weight for centre A is 0 unless A's exponent is below B's limit, so partners
#: outside the image weigh 0), and the colour the colour term compares (_D: a copy of _C for the "linear"
#: distance; a run-time channel offset or a second kernel to skip the copy measured slower or compiled
#: badly, docs/benchmarks.md).
#: The log2(e) factors make the exponents base-2: w = 2^(−e2), e2 = e·log2(e).
_F, _K, _C, _V, _T, _L = 0, FEATURE_CHANNELS, 2 * FEATURE_CHANNELS, 2 * FEATURE_CHANNELS + 3, \
    2 * FEATURE_CHANNELS + 6, 2 * FEATURE_CHANNELS + 7
_M = 2 * FEATURE_CHANNELS + 8
_D = 2 * FEATURE_CHANNELS + 9
_NCH = 2 * FEATURE_CHANNELS + 12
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
    differences once (of the compared colour _D), then e_A with A's coefficients and e_B with B's (base 2),
    w = 2^(−e) if e is below the partner's limit, else 0; aa += (w_A, w_A·c_B), ab += (w_B, w_B·c_A). ra/aa: flat rows of stride CA,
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
            d = ra[(_D + c) * CA + k] - rb[(_D + c) * CB + k]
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


_V16 = ir.VectorType(ir.FloatType(), 16)
_I32X16 = ir.VectorType(ir.IntType(32), 16)
#: the bilateral kernel's fast-math flags (_BILATERAL_OPTS) on the explicit vector code
_FM = ("nnan", "ninf", "nsz", "arcp", "contract", "afn")


def _is_f32_vector(t) -> bool:
    return isinstance(t, types.Array) and t.dtype == types.float32 and t.ndim == 1 and t.layout == "C"


def _is_int64_tuple(t, n: int) -> bool:
    return isinstance(t, types.UniTuple) and len(t) == n and isinstance(t.dtype, types.Integer) \
        and t.dtype.bitwidth == 64


def _make_pair_block(nrows: int, scaled: bool = False):
    """An intrinsic ``block(ra, aa, ia, ring, abr, offs, s2s)``: 16 lanes of the pairs (A, B_i) at one dx for
    nrows partner rows B_0 .. B_{nrows-1} of the ring, as explicit 512-bit vector code, so that A's 38 channels
    are loaded once for all the rows (LLVM's loop vectoriser does not vectorise _pair_pass written for two rows:
    too many run-time alias checks). A = lanes ia .. ia + 15 of ra (channel stride CA), its sums in aa at the
    same offsets; B_i = lanes offs[i] .. of ring (channel stride CB), its sums in abr from offs[nrows + i], at
    squared distance s2s[i]. Per row the operations and their order are _pair_pass's; A's sums add the rows
    in order. All arrays 1-D C-contiguous float32, offsets int64, no bounds checks (the caller's layout).
    Two rows measured best (three and four: no faster, more registers spilled; docs/benchmarks.md).

    ``scaled``: ``block(ra, aa, ia, ring, abr, offs, s2s, scales)`` with ``scales`` a tuple of float32: the
    weights 2^(−s·e) of every exponent scale s (cut off where s·e reaches the limit) from one exponent, scale
    j's four sums at channels 4j .. 4j + 3 of aa and abr (lbf-select's candidates, lbf.filter.selection)."""

    def codegen(context, builder, signature, args):
        ra_v, aa_v, ia_v, ring_v, abr_v, offs_v, s2s_v = args[:7]
        at = signature.args

        def data(k, v):
            return context.make_array(at[k])(context, builder, v).data

        pra, paa, pring, pabr = data(0, ra_v), data(1, aa_v), data(3, ring_v), data(4, abr_v)
        i64 = ir.IntType(64)
        vp = _V16.as_pointer()

        def addr(ptr, base, off):
            return builder.bitcast(builder.gep(ptr, [builder.add(base, ir.Constant(i64, off))]), vp)

        def ld(ptr, base, off):
            return builder.load(addr(ptr, base, off), align=4)

        def st(ptr, base, off, v):
            builder.store(v, addr(ptr, base, off), align=4)

        def const(x):
            return ir.Constant(_V16, [float(np.float32(x))] * 16)

        def splat(x):
            v = builder.insert_element(ir.Constant(_V16, ir.Undefined), x, ir.Constant(ir.IntType(32), 0))
            return builder.shuffle_vector(v, ir.Constant(_V16, ir.Undefined), ir.Constant(_I32X16, [0] * 16))

        def add(a, b):
            return builder.fadd(a, b, flags=_FM)

        def sub(a, b):
            return builder.fsub(a, b, flags=_FM)

        def mul(a, b):
            return builder.fmul(a, b, flags=_FM)

        floor = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V16, [_V16]), "llvm.floor.v16f32")
        half, one, zero = const(0.5), const(1.0), const(0.0)
        cP = [const(c) for c in (_P1, _P2, _P3, _P4, _P5)]
        ones_bits, step = const(_EXP_ONE_BITS), const(_EXP_STEP)

        def exp2_neg(e):
            n = builder.call(floor, [add(e, half)], fastmath=_FM)
            x = sub(n, e)
            p = add(cP[3], mul(x, cP[4]))
            p = add(cP[2], mul(x, p))
            p = add(cP[1], mul(x, p))
            p = add(cP[0], mul(x, p))
            p = add(one, mul(x, p))
            bits = builder.fptosi(sub(ones_bits, mul(n, step)), _I32X16)
            return mul(p, builder.bitcast(bits, _V16))

        rows = range(nrows)
        ib = [builder.extract_value(offs_v, i) for i in rows]
        jb = [builder.extract_value(offs_v, nrows + i) for i in rows]
        s2 = [splat(builder.extract_value(s2s_v, i)) for i in rows]
        eps = const(COLOR_VAR_EPS)

        def A(ch):
            return ld(pra, ia_v, ch * CA)

        def B(i, ch):
            return ld(pring, ib[i], ch * CB)

        ta = A(_T)
        ea = [mul(ta, s2[i]) for i in rows]
        eb = [mul(B(i, _T), s2[i]) for i in rows]

        def features(qs, ea, eb):
            for q in qs:
                f, k = A(_F + q), A(_K + q)
                for i in rows:
                    d = sub(f, B(i, _F + q))
                    d = mul(d, d)
                    ea[i] = add(ea[i], mul(k, d))
                    eb[i] = add(eb[i], mul(B(i, _K + q), d))

        features(range(_HALF), ea, eb)
        cd = [zero] * nrows
        for c in range(3):
            da = A(_D + c)
            va = add(eps, A(_V + c))
            for i in rows:
                d = sub(da, B(i, _D + c))
                cd[i] = add(cd[i], builder.fdiv(mul(d, d), add(va, B(i, _V + c)), flags=_FM))
        la = A(_L)
        ea2 = [mul(la, cd[i]) for i in rows]
        eb2 = [mul(B(i, _L), cd[i]) for i in rows]
        features(range(_HALF, FEATURE_CHANNELS), ea2, eb2)
        ma = A(_M)

        def weight(e, limit):
            return builder.select(builder.fcmp_ordered("<", e, limit, flags=_FM), exp2_neg(e), zero)

        ea = [add(ea[i], ea2[i]) for i in rows]
        eb = [add(eb[i], eb2[i]) for i in rows]
        # one exponent scale: the exponents as they are (no multiply: the plain filter's bits)
        scales = [None] if len(args) == 7 else [splat(builder.extract_value(args[7], j))
                                                 for j in range(len(signature.args[7]))]
        for j, sc in enumerate(scales):
            wa = [weight(e if sc is None else mul(e, sc), B(i, _M)) for i, e in enumerate(ea)]
            wb = [weight(e if sc is None else mul(e, sc), ma) for e in eb]
            base = 4 * j
            acc = ld(paa, ia_v, base * CA)
            for i in rows:
                acc = add(acc, wa[i])
            st(paa, ia_v, base * CA, acc)
            for i in rows:
                st(pabr, jb[i], base * CB, add(ld(pabr, jb[i], base * CB), wb[i]))
            for c in range(3):
                ca = A(_C + c)
                o = (base + 1 + c) * CA
                acc = ld(paa, ia_v, o)
                for i in rows:
                    acc = add(acc, mul(wa[i], B(i, _C + c)))
                st(paa, ia_v, o, acc)
                o = (base + 1 + c) * CB
                for i in rows:
                    st(pabr, jb[i], o, add(ld(pabr, jb[i], o), mul(wb[i], ca)))
        return context.get_dummy_value()

    def accepts(ra, aa, ia, ring, abr, offs, s2s) -> bool:
        return (all(_is_f32_vector(t) for t in (ra, aa, ring, abr)) and isinstance(ia, types.Integer)
                and ia.bitwidth == 64 and _is_int64_tuple(offs, 2 * nrows) and isinstance(s2s, types.UniTuple)
                and len(s2s) == nrows and s2s.dtype == types.float32)

    if scaled:
        @intrinsic
        def scaled_block(typingctx, ra, aa, ia, ring, abr, offs, s2s, scales):
            if not (accepts(ra, aa, ia, ring, abr, offs, s2s) and isinstance(scales, types.UniTuple)
                    and scales.dtype == types.float32):
                return None
            return types.void(ra, aa, ia, ring, abr, offs, s2s, scales), codegen

        return scaled_block

    @intrinsic
    def block(typingctx, ra, aa, ia, ring, abr, offs, s2s):
        if not accepts(ra, aa, ia, ring, abr, offs, s2s):
            return None
        return types.void(ra, aa, ia, ring, abr, offs, s2s), codegen

    return block


#: The bilateral kernel's pair pass for two partner rows at once.
_pair_block2 = _make_pair_block(2)
#: The same for several exponent scales (_filter_bilateral's ``scales``), for two partner rows and for one.
_pair_block2_scaled = _make_pair_block(2, scaled=True)
_pair_block1_scaled = _make_pair_block(1, scaled=True)

@njit(inline="always", error_model="numpy")
def _aligned(n):
    """A zeroed float32 array of n elements whose data starts at a multiple of 64 bytes (whole cache lines
    for the vector loads of the first partners)."""
    buf = np.zeros(n + 16, np.float32)
    off = ((64 - buf.ctypes.data % 64) % 64) // 4
    return buf[off:off + n]


@njit(inline="always", error_model="numpy")
def _copy_row(dst, stride, pk, y, x0, n, nch, limit_ch):
    """dst[ch·stride + k] = pk[ch, y, x0 + k] for ch < nch, k < n (0 outside the image, but −1 in channel
    limit_ch: the pair limit of a pixel outside the image rejects every partner). Inlined, so nch and
    limit_ch are the caller's compile-time constants."""
    w = pk.shape[2]
    zero = np.float32(0.0)
    qlo, qhi = max(0, x0), min(w, x0 + n)
    for ch in range(nch):
        fill = np.float32(-1.0) if ch == limit_ch else zero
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
    """acc[c, row, x0 + k] += src[c·stride + k] for every channel c of acc, the image columns among x0 .. x0 + n."""
    for c in range(acc.shape[0]):
        for x in range(max(0, x0), min(w, x0 + n)):
            acc[c, row, x] += src[c * stride + x - x0]


@njit(**_BILATERAL_OPTS)
def _filter_bilateral(start, stop, pk, radius, band_h, cutoff, accs, scales=None):
    """"bilateral" variant, sums of bands [start, stop) of band_h rows into accs (bands, 4, band_h + radius, W).

    pk (_NCH, H, W) float32: the packed channels (_F.._D above). A band computes each pixel pair (p, p + o)
    whose first partner p lies in its rows, once, for o in the half plane (dy > 0, or dy = 0 and dx > 0):
    it serves both centres, p with offset o and p + o with offset −o. accs[b, :, i] is row y0 + i of band b:
    (Σw, Σw·c) of its own rows (i < band_h, starting at the centre's (1, c)), then the partial sums of the
    radius rows below that the band's pairs reach (_finish_bilateral adds them in a fixed order).
    Per band: 64-column chunks of first partners, then rows y, dy and dx; the partner rows y .. y + radius
    of a chunk are a ring of packed scratch rows (each row copied once per chunk), with their sums next to
    them (flushed when the row leaves the ring).
    ``scales`` (a tuple of K float32 > 0, or None: one, 1): the sums of the weights 2^(−s·e) for each exponent
    scale s, scale j's at accs channels 4j .. 4j + 3 (accs (bands, 4K, ...)); None compiles the plain kernel
    (numba prunes the branches on it)."""
    _prefer_512_bit()
    h, w = pk.shape[1], pk.shape[2]
    r = radius
    nring = r + 1
    zero = np.float32(0.0)
    nacc = accs.shape[1]  # 4 per exponent scale
    smin = np.float32(1.0)
    if scales is not None:
        for sc in scales:
            smin = min(smin, sc)
    ra = _aligned(_NCH * CA)
    aa = _aligned(nacc * CA)
    ring = _aligned(nring * _NCH * CB)
    abr = _aligned(nring * nacc * CB)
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
                for j in range(0, nacc, 4):
                    acc[j, i, x] = np.float32(1.0) if own else zero  # the centre itself: e = 0, w = 1
                    for c in range(3):
                        acc[j + 1 + c, i, x] = pk[_C + c, y0 + i, x] if own else zero
        t0min = np.float32(np.inf)
        for y in range(y0, ye):
            for x in range(w):
                t0min = min(t0min, pk[_T, y, x] * smin)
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
                            _flush(acc, slot_row[s] - y0, abr[s * nacc * CB:], CB, boff, CB, w)
                        _copy_row(ring[s * _NCH * CB:(s + 1) * _NCH * CB], CB, pk, yb, boff, CB, _NCH, _M)
                        ab = abr[s * nacc * CB:(s + 1) * nacc * CB]
                        for k in range(nacc * CB):
                            ab[k] = zero
                        slot_row[s] = yb
                    _copy_row(ra, CA, pk, y, c0, CA, _NCH, _M)
                    for k in range(nacc * CA):
                        aa[k] = zero
                    dymax = min(r, h - 1 - y)
                    # dy = 0 alone (dx > 0 only), then partner rows in twos (A's channels loaded once for both)
                    dy = 0
                    while dy <= dymax:
                        two = dy > 0 and dy + 1 <= dymax
                        s = (y + dy) % nring
                        s_next = (y + dy + 1) % nring
                        rb = ring[s * _NCH * CB:(s + 1) * _NCH * CB]
                        ab = abr[s * nacc * CB:(s + 1) * nacc * CB]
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
                            if scales is None:
                                if two:
                                    for j in range(0, kn, _VEC):
                                        _pair_block2(ra, aa, ka + j, ring, abr,
                                                     (s * _NCH * CB + kb + j, s_next * _NCH * CB + kb + j,
                                                      s * 4 * CB + kb + j, s_next * 4 * CB + kb + j),
                                                     (s2, np.float32((dy + 1) * (dy + 1) + dx * dx)))
                                else:
                                    _pair_pass(ra[ka:], rb[kb:], aa[ka:], ab[kb:], kn, s2)
                            elif two:
                                for j in range(0, kn, _VEC):
                                    _pair_block2_scaled(ra, aa, ka + j, ring, abr,
                                                        (s * _NCH * CB + kb + j, s_next * _NCH * CB + kb + j,
                                                         s * nacc * CB + kb + j, s_next * nacc * CB + kb + j),
                                                        (s2, np.float32((dy + 1) * (dy + 1) + dx * dx)), scales)
                            else:
                                for j in range(0, kn, _VEC):
                                    _pair_block1_scaled(ra, aa, ka + j, ring, abr,
                                                        (s * _NCH * CB + kb + j, s * nacc * CB + kb + j), (s2,),
                                                        scales)
                        dy += 2 if two else 1
                    _flush(acc, y - y0, aa, CA, c0, CA, w)
                for s in range(nring):
                    if slot_row[s] >= 0:
                        _flush(acc, slot_row[s] - y0, abr[s * nacc * CB:], CB, boff, CB, w)


@njit(**_KERNEL_OPTS)
def _finish_bilateral(start, stop, accs, band_h, radius, out, inverse_weights=None):
    """out rows of bands [start, stop): a band's own sums plus the partial sums the bands above it left in
    their extra rows, in the fixed order band − 1, band − 2, ..., then out = Σw·c / Σw. out (K, H, W, 3): one
    image per exponent scale (accs channels 4k .. 4k + 3); ``inverse_weights`` (K, H, W), if given, gets 1 / Σw
    (the centre's own weight in its output: ∂out/∂c of the pixel with the weights held fixed)."""
    h, w = out.shape[1], out.shape[2]
    s = np.empty(4, np.float32)
    for k in range(out.shape[0]):
        for band in range(start, stop):
            y0 = band * band_h
            for y in range(y0, min(h, y0 + band_h)):
                for x in range(w):
                    for c in range(4):
                        s[c] = accs[band, 4 * k + c, y - y0, x]
                    j = band - 1
                    while j >= 0 and y - j * band_h < band_h + radius:
                        for c in range(4):
                            s[c] += accs[j, 4 * k + c, y - j * band_h, x]
                        j -= 1
                    inv = np.float32(1.0) / s[0]
                    for c in range(3):
                        out[k, y, x, c] = s[1 + c] * inv
                    if inverse_weights is not None:
                        inverse_weights[k, y, x] = inv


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
                        wgt = np.float64(_exp_neg5(e))
                        den += wgt
                        s0 += wgt * col[0, yj, xj]
                        s1 += wgt * col[1, yj, xj]
                        s2c += wgt * col[2, yj, xj]
            out[y, x, 0] = s0 / den
            out[y, x, 1] = s1 / den
            out[y, x, 2] = s2c / den


# ---------------------------------------------------------------- nlm: symmetric pairs in bands, patch distances per offset

#: Packed per-pixel channels of the nlm kernel (first axis of its ``pk``): features, coefficients·log2(e),
#: colour, θ0·log2(e), θ_nlm·log2(e)/(3·(2·patch_r + 1)²) and the exponent limit (as _M above).
_NF, _NK, _NC, _NT, _NN = 0, FEATURE_CHANNELS, 2 * FEATURE_CHANNELS, 2 * FEATURE_CHANNELS + 3, \
    2 * FEATURE_CHANNELS + 4
_NM = 2 * FEATURE_CHANNELS + 5
_NNCH = 2 * FEATURE_CHANNELS + 6
#: Columns of first partners whose patch distances are computed together (4 chunks of CA: the patch margin
#: of the distance pass is then 2·patch_r per 256 columns, not per 64), and the widths of the scratch rows:
#: packed partners (SC + DXB), colour + variance with the patch margin (first partners SC + 64, partners
#: SC + DXB + 64), so patch radii up to NLM_MAX_PATCH_RADIUS fit. Compile-time constants, as CA and CB.
SC = 4 * CA
_SB = SC + DXB
_GA = SC + 64
_GB = SC + DXB + 64
NLM_MAX_PATCH_RADIUS = 24
#: Horizontal offsets whose patch distances are kept at a time (a table row per offset, and per offset the
#: 2·patch_r + 1 last rows of colour terms and the running column sums).
NLM_DXS = 16


@njit(inline="always", fastmath=True, error_model="numpy")
def _pair_pass_nlm(ra, rb, aa, ab, dd, n, s2):
    """_pair_pass with the patch distance for the colour term: e_A += N_A·max(0, dd[k]), e_B += N_B·max(0,
    dd[SC + k]) (the two directions' patch sums). ra/aa: stride SC, rb: _SB, ab: CB."""
    zero = np.float32(0.0)
    for k in range(n):
        ea = ra[_NT * SC + k] * s2
        eb = rb[_NT * _SB + k] * s2
        for q in range(_HALF):
            d = ra[(_NF + q) * SC + k] - rb[(_NF + q) * _SB + k]
            d = d * d
            ea += ra[(_NK + q) * SC + k] * d
            eb += rb[(_NK + q) * _SB + k] * d
        ea2 = ra[_NN * SC + k] * max(zero, dd[k])
        eb2 = rb[_NN * _SB + k] * max(zero, dd[SC + k])
        for q in range(_HALF, FEATURE_CHANNELS):
            d = ra[(_NF + q) * SC + k] - rb[(_NF + q) * _SB + k]
            d = d * d
            ea2 += ra[(_NK + q) * SC + k] * d
            eb2 += rb[(_NK + q) * _SB + k] * d
        ea += ea2
        eb += eb2
        wa = _exp2_neg(ea)
        wb = _exp2_neg(eb)
        wa = wa if ea < rb[_NM * _SB + k] else zero
        wb = wb if eb < ra[_NM * SC + k] else zero
        aa[k] += wa
        ab[k] += wb
        for c in range(3):
            aa[(1 + c) * SC + k] += wa * rb[(_NC + c) * _SB + k]
            ab[(1 + c) * CB + k] += wb * ra[(_NC + c) * SC + k]


@njit(inline="always", error_model="numpy")
def _copy_color_row(dst, stride, col, cvar, y, x0, n):
    """dst[c·stride + k] = col[c, y', x'] and dst[(3 + c)·stride + k] = cvar[c, y', x'] for k < n, (y', x') =
    (y, x0 + k) clamped into the image (patch pixels outside it take the nearest border value)."""
    h, w = col.shape[1], col.shape[2]
    yc = min(h - 1, max(0, y))
    for c in range(3):
        du = dst[c * stride:c * stride + n]
        dv = dst[(3 + c) * stride:(3 + c) * stride + n]
        su = col[c, yc]
        sv = cvar[c, yc]
        for k in range(n):
            x = min(w - 1, max(0, x0 + k))
            du[k] = su[x]
            dv[k] = sv[x]


@njit(**_BILATERAL_OPTS)
def _filter_nlm(start, stop, pk, col, cvar, radius, patch_r, band_h, accs):
    """"nlm" variant, sums of bands [start, stop) of band_h rows into accs (bands, 4, band_h + radius, W), as
    _filter_bilateral (the same pairs, once each, the same accumulator layout and _finish_bilateral after it).

    pk (_NNCH, H, W) float32: the packed channels (_NF.._NM); col, cvar (3, H, W) float32. The colour term of a
    pair (p, q = p + o) is the patch sum D(p, q) = Σ_s g(p + s, q + s), s in the (2·patch_r + 1)² patch, with
    g(a, b) = Σ_c (d_c² − (V_ac + min(V_ac, V_bc))) / (eps + V_ac + V_bc), d_c = u_ac − u_bc (and D(q, p) with
    V_b in place of V_a in the numerator: both from the same position pairs). Per band and offset block:
    superchunks of SC columns of first partners; per superchunk, offset row dy and group of NLM_DXS offsets
    dx: for each g row (the band's rows plus the patch margin, top to bottom) and dx, the g row of both
    directions, the running sums of the last 2·patch_r + 1 g rows (started at the band's top row: a fixed
    grid), their horizontal patch sums (the distance table row); then each 64-column chunk's pair passes of
    the band row that just became complete. Each chunk keeps its own partner sums (flushed in chunk order),
    so the bits depend on the band and 64-column grids only."""
    _prefer_512_bit()
    h, w = pk.shape[1], pk.shape[2]
    r = radius
    pr = patch_r
    np_ = 2 * pr + 1
    zero = np.float32(0.0)
    eps = np.float32(COLOR_VAR_EPS)
    cutoff = _CUTOFF2
    nrow = band_h + r  # partner rows of a band
    ra = _aligned(band_h * _NNCH * SC)
    rb = _aligned(nrow * _NNCH * _SB)
    ga = _aligned((band_h + 2 * pr) * 6 * _GA)
    gb = _aligned((nrow + 2 * pr) * 6 * _GB)
    aa = _aligned(band_h * 4 * SC)
    abr = _aligned((SC // CA) * nrow * 4 * CB)
    gring = _aligned(NLM_DXS * np_ * 2 * _GA)
    vsum = _aligned(NLM_DXS * 2 * _GA)
    dtab = _aligned(NLM_DXS * 2 * SC)
    dxs_ok = np.zeros(NLM_DXS, np.bool_)
    nsc = (w + SC - 1) // SC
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
                    acc[1 + c, i, x] = pk[_NC + c, y0 + i, x] if own else zero
        t0min = np.float32(np.inf)
        for y in range(y0, ye):
            for x in range(w):
                t0min = min(t0min, pk[_NT, y, x])
        for blk in range(nblk):
            lo = -r + blk * DXB
            hi = min(r, lo + DXB - 1)
            for sc in range(nsc):
                C0 = sc * SC
                nch = (min(w, C0 + SC) - C0 + CA - 1) // CA  # chunks of this superchunk
                sw = nch * CA
                gw = -(-(sw + 2 * pr) // _VEC) * _VEC  # g columns: the first partners' plus the patch margin
                boff = C0 + lo  # rb/ab index = column − boff (ab: − (c0 + lo))
                for i in range(y1 - y0):
                    _copy_row(ra[i * _NNCH * SC:(i + 1) * _NNCH * SC], SC, pk, y0 + i, C0, SC, _NNCH, _NM)
                for i in range(ye - y0):
                    _copy_row(rb[i * _NNCH * _SB:(i + 1) * _NNCH * _SB], _SB, pk, y0 + i, boff, _SB, _NNCH, _NM)
                for i in range(y1 - y0 + 2 * pr):
                    _copy_color_row(ga[i * 6 * _GA:(i + 1) * 6 * _GA], _GA, col, cvar, y0 - pr + i, C0 - pr, _GA)
                for i in range(ye - y0 + 2 * pr):
                    _copy_color_row(gb[i * 6 * _GB:(i + 1) * 6 * _GB], _GB, col, cvar, y0 - pr + i, boff - pr, _GB)
                for k in range(band_h * 4 * SC):
                    aa[k] = zero
                for k in range(nch * nrow * 4 * CB):
                    abr[k] = zero
                for dy in range(0, min(r, h - 1 - y0) + 1):
                    nty = min(y1, h - dy) - y0  # band rows whose partner row is in the image
                    dxlo = max(lo, 1) if dy == 0 else lo
                    for dx0 in range(dxlo, hi + 1, NLM_DXS):
                        ndx = min(NLM_DXS, hi + 1 - dx0)
                        any_ok = False
                        for j in range(ndx):
                            dx = dx0 + j
                            ok = t0min * np.float32(dy * dy + dx * dx) < cutoff
                            ok = ok and max(0, -dx) < min(w, w - dx)
                            dxs_ok[j] = ok
                            any_ok = any_ok or ok
                        if not any_ok:
                            continue
                        for k in range(NLM_DXS * np_ * 2 * _GA):
                            gring[k] = zero
                        for k in range(NLM_DXS * 2 * _GA):
                            vsum[k] = zero
                        for gy in range(nty + 2 * pr):
                            slot = gy % np_
                            ty = gy - 2 * pr  # the band row whose patch rows are now all summed
                            for j in range(ndx):
                                if not dxs_ok[j]:
                                    continue
                                dx = dx0 + j
                                # g of both directions for columns C0 − pr + k, rows y0 − pr + gy (and + dy)
                                pa_ = ga[gy * 6 * _GA:]
                                pb_ = gb[(gy + dy) * 6 * _GB + dx - lo:]
                                gr = gring[(j * np_ + slot) * 2 * _GA:]
                                vs = vsum[j * 2 * _GA:]
                                for k in range(gw):
                                    g1 = zero
                                    g2 = zero
                                    for c in range(3):
                                        va = pa_[(3 + c) * _GA + k]
                                        vb = pb_[(3 + c) * _GB + k]
                                        d = pa_[c * _GA + k] - pb_[c * _GB + k]
                                        t = d * d - min(va, vb)
                                        inv = _ONE / (eps + va + vb)
                                        g1 += (t - va) * inv
                                        g2 += (t - vb) * inv
                                    vs[k] = vs[k] + g1 - gr[k]
                                    vs[_GA + k] = vs[_GA + k] + g2 - gr[_GA + k]
                                    gr[k] = g1
                                    gr[_GA + k] = g2
                                if ty >= 0:
                                    dd = dtab[j * 2 * SC:]
                                    if np_ == 7:
                                        for k in range(sw):
                                            dd[k] = vs[k] + vs[k + 1] + vs[k + 2] + vs[k + 3] + vs[k + 4] + \
                                                vs[k + 5] + vs[k + 6]
                                            dd[SC + k] = vs[_GA + k] + vs[_GA + k + 1] + vs[_GA + k + 2] + \
                                                vs[_GA + k + 3] + vs[_GA + k + 4] + vs[_GA + k + 5] + vs[_GA + k + 6]
                                    else:
                                        for k in range(sw):
                                            dd[k] = vs[k]
                                            dd[SC + k] = vs[_GA + k]
                                        for sx in range(1, np_):
                                            for k in range(sw):
                                                dd[k] += vs[k + sx]
                                                dd[SC + k] += vs[_GA + k + sx]
                            if ty < 0:
                                continue
                            y = y0 + ty
                            for cbl in range(nch):
                                c0 = C0 + cbl * CA
                                for j in range(ndx):
                                    if not dxs_ok[j]:
                                        continue
                                    dx = dx0 + j
                                    s2 = np.float32(dy * dy + dx * dx)
                                    pa = max(0, -dx, c0)
                                    pb = min(w, w - dx, c0 + CA)
                                    if pa >= pb:
                                        continue
                                    ka = ((pa - c0) // _VEC) * _VEC
                                    kn = min(CA, -(-(pb - c0) // _VEC) * _VEC) - ka
                                    xa = c0 - C0 + ka
                                    kb = ka + dx - lo
                                    _pair_pass_nlm(ra[ty * _NNCH * SC + xa:], rb[(ty + dy) * _NNCH * _SB + xa + dx - lo:],
                                                   aa[ty * 4 * SC + xa:],
                                                   abr[((cbl * nrow + ty + dy) * 4) * CB + kb:],
                                                   dtab[j * 2 * SC + xa:], kn, s2)
                # flush, chunk by chunk: first partners, then partners
                for cbl in range(nch):
                    c0 = C0 + cbl * CA
                    for i in range(y1 - y0):
                        _flush(acc, i, aa[i * 4 * SC + c0 - C0:], SC, c0, CA, w)
                    for i in range(ye - y0):
                        _flush(acc, i, abr[(cbl * nrow + i) * 4 * CB:], CB, c0 + lo, CB, w)


def _pack_nlm(col, feat, coef, theta0, theta_nlm, patch_r) -> np.ndarray:
    """(_NNCH, H, W) float32: the per-pixel channels of the nlm kernel (_NF.._NM), the exponent factors times
    log2(e), θ_nlm also divided by the patch's term count (so the kernel adds N·max(0, D), D the patch sum)."""
    h, w = theta0.shape
    pk = np.empty((_NNCH, h, w), np.float32)
    pk[_NF:_NF + FEATURE_CHANNELS] = feat
    np.multiply(coef, np.float32(_LOG2E64), out=pk[_NK:_NK + FEATURE_CHANNELS], casting="unsafe")
    pk[_NC:_NC + 3] = col
    np.multiply(theta0, np.float32(_LOG2E64), out=pk[_NT], casting="unsafe")
    npatch = 3 * (2 * patch_r + 1) ** 2
    np.multiply(theta_nlm, np.float32(_LOG2E64 / npatch), out=pk[_NN], casting="unsafe")
    pk[_NM] = _CUTOFF2
    return pk


def _run_nlm(col, cvar, feat, coef, theta0, theta_nlm, radius: int, patch_r: int,
             band_h: int = BAND_H) -> np.ndarray:
    h, w = theta0.shape
    radius, patch_r, band_h = int(radius), int(patch_r), int(band_h)
    if band_h < 1:
        raise ValueError(f"band height must be >= 1, got {band_h}")
    if patch_r > NLM_MAX_PATCH_RADIUS:
        raise ValueError(f"nlm_patch_radius {patch_r} is above the fast filter's maximum {NLM_MAX_PATCH_RADIUS}")
    pk = _pack_nlm(col, feat, coef, theta0, theta_nlm, patch_r)
    bands = -(-h // band_h)
    accs = np.empty((bands, 4, min(band_h + radius, h), w), np.float32)
    out = np.empty((h, w, 3), np.float32)
    run(_filter_nlm, bands, pk, col, cvar, radius, patch_r, band_h, accs)
    run(_finish_bilateral, bands, accs, band_h, radius, out[None])
    return out


#: The θ index of each of the 13 feature channels' group (θ_1.. after the spatial θ_0; channels.SECONDARY_GROUPS).
_THETA_OF_CHANNEL = np.array([1 + g for g, sl in enumerate(group_slices().values()) for _ in range(sl.start, sl.stop)],
                             np.int64)


@njit(inline="always", error_model="numpy")
def _coefficient(var, theta_group, floor):
    """θ_group / max(floor, σ²) in float32, in two roundings: 1 / max(floor, σ²) (NaN kept, as np.maximum),
    then × θ_group. The one definition for the planar path and the packing kernel (their bits must agree)."""
    v = floor if var < floor else var
    return (np.float32(1.0) / v) * theta_group


@njit(cache=True, nogil=True, error_model="numpy")
def _coefficient_rows(start, stop, fvar, theta, floor, out):
    """Rows [start, stop) of out (13, H, W) float32 <- _coefficient of fvar (H, W, 13) with each channel's θ."""
    w = out.shape[2]
    for y in range(start, stop):
        for q in range(FEATURE_CHANNELS):
            t = _THETA_OF_CHANNEL[q]
            o = out[q, y]
            for x in range(w):
                o[x] = _coefficient(fvar[y, x, q], theta[y, x, t], floor)


def _planar(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(a, -1, 0), dtype=np.float32)


def planar_inputs(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig):
    """The kernels' planar float32 inputs: col, cvar (3, H, W), feat, coef (13, H, W), theta0 (H, W).

    coef = θ_group / max(floor, σ²_iq) per centre pixel and feature channel; theta (H, W, K) float32."""
    col, cvar, feat = _planar(inputs.color), _planar(inputs.color_var), _planar(inputs.features)
    if feat.shape[0] != FEATURE_CHANNELS:
        raise ValueError(f"features have {feat.shape[0]} channels, expected {FEATURE_CHANNELS}")
    coef = _feature_coefficients(inputs, theta, config)
    return col, cvar, feat, coef, np.ascontiguousarray(theta[..., 0])


def _feature_coefficients(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig) -> np.ndarray:
    """(13, H, W) float32: θ_group / max(floor, σ²_iq) per centre pixel and feature channel."""
    f32 = np.float32
    fvar = np.ascontiguousarray(inputs.feature_var, dtype=f32)
    out = np.empty((fvar.shape[2], fvar.shape[0], fvar.shape[1]), f32)
    run(_coefficient_rows, fvar.shape[0], fvar, np.ascontiguousarray(theta, dtype=f32),
        f32(config.feature_var_floor), out)
    return out


def apply_filter(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig,
                 *, tile: tuple[int, int] | None = None) -> np.ndarray:
    """Filter the whole image: (H, W, 3) float32 from ``inputs`` and per-pixel ``theta`` (H, W, K) float32.

    K = config.num_theta, order channels.THETA_NAMES (+ THETA_NLM_COLOR for the "nlm" variant,
    THETA_COLOR_WEIGHT for "bilateral_color", then THETA_NOISY_BLEND with noisy_blend), all >= 0.
    ``tile`` has no effect (kept for callers that pass one): the work items of every variant are bands of
    BAND_H rows, and the result does not depend on the thread count, bit for bit.
    With ``config.color_guard_radius`` θ_colour is first raised at the guarded pixels (lbf.filter.color_guard).
    With ``config.albedo_demodulation`` the kernels filter lbf.filter.demodulation.demodulated(inputs) and the
    output is multiplied by its remodulation factor. With ``config.noisy_blend`` theta's last channel is β and the
    result is lbf.filter.blend.blend(filtered, inputs.color, β).
    Raises ValueError on a shape mismatch, non-finite or negative theta, or (nlm) a patch radius above
    NLM_MAX_PATCH_RADIUS.
    """
    theta = _checked_theta(inputs, theta, config)
    noisy = inputs.color
    theta, beta, config = without_blend(theta, config)
    # the guard from the colour before demodulating
    theta = guarded_theta(theta.astype(np.float32, copy=False), guard_color(inputs, config), config)
    inputs, remodulation = demodulated(inputs, config)
    out = _filter(inputs, theta, config)
    if remodulation is not None:
        np.multiply(out, remodulation, out=out)
    return out if beta is None else blend(out, noisy, beta)


def _checked_theta(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig) -> np.ndarray:
    """``theta`` as an array after apply_filter's checks (shape, finite, >= 0)."""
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
    return theta


def has_pair_kernel(config: FilterConfig) -> bool:
    """True when ``config``'s filter runs on the symmetric pair kernel (_filter_bilateral): the "bilateral" and
    "bilateral_color" variants with the "pixel" spatial term, no noisy blend. Only it gives the weight sums."""
    return config.variant != "nlm" and config.spatial != "mean_position" and not config.noisy_blend


def scaled_config(config: FilterConfig, scale: float) -> FilterConfig:
    """The config whose filter, given θ·scale, has every exponent times ``scale``: the guard off (it acted on the
    unscaled θ) and, for "bilateral", the constant colour coefficient λ times ``scale`` (the other variants'
    colour terms scale with θ)."""
    lam = config.color_coefficient * scale if config.variant == "bilateral" else config.color_coefficient
    return replace(config, color_guard_radius=0, color_coefficient=lam)


def apply_filter_scales(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig,
                        scales: tuple[float, ...], inverse_weights: np.ndarray | None = None) -> np.ndarray:
    """(K, H, W, 3) float32: the filter with every exponent multiplied by each of the K ``scales`` (> 0).

    The colour guard raises θ_colour first, from the unscaled θ, so image k is ``apply_filter`` of the guarded θ
    times ``scales[k]`` with scaled_config(config, scales[k]) (within float32 rounding: here the exponent is
    scaled, there θ; bit for bit for powers of two).
    The pair kernel ("bilateral" / "bilateral_color" with the "pixel" spatial term) computes all K in one pass
    over the pixel pairs; "nlm" and "mean_position" run apply_filter once per scale. Not for the noisy blend.
    ``inverse_weights`` ((K, H, W) float32, pair kernel only) receives each pixel's 1 / Σw, the derivative of its
    output by its own colour with the weights held fixed (the demodulation's factor cancels).
    """
    scales = tuple(float(s) for s in scales)
    if not scales or any(not np.isfinite(s) or s <= 0 for s in scales):
        raise ValueError(f"exponent scales must be finite and > 0, got {scales}")
    if config.noisy_blend:
        raise ValueError("exponent scales are not defined with the noisy blend (its β is no exponent factor)")
    theta = _checked_theta(inputs, theta, config).astype(np.float32, copy=False)
    theta = guarded_theta(theta, guard_color(inputs, config), config)
    if not has_pair_kernel(config):
        if inverse_weights is not None:
            raise ValueError("the weight sums come from the pair kernel only (not 'nlm', not 'mean_position')")
        return np.stack([apply_filter(inputs, theta * np.float32(s), scaled_config(config, s)) for s in scales])
    inputs, remodulation = demodulated(inputs, config)
    out = _run_bilateral(_pack_inputs(inputs, theta, color_coefficients(theta, config), config), config.radius,
                         cutoff=config.exponent_cutoff, scales=scales, inverse_weights=inverse_weights)
    if remodulation is not None:
        np.multiply(out, remodulation, out=out)
    return out


def _filter(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig) -> np.ndarray:
    """apply_filter's kernels on checked float32 ``theta`` (demodulation done by the caller)."""
    h, w = inputs.height, inputs.width
    if config.variant == "nlm":
        col, cvar, feat, coef, theta0 = planar_inputs(inputs, theta, config)
        return _run_nlm(col, cvar, feat, coef, theta0, np.ascontiguousarray(theta[..., 6]), config.radius,
                        config.nlm_patch_radius)
    lam = color_coefficients(theta, config)
    if config.spatial == "mean_position":
        if inputs.screen_offset is None:
            raise ValueError("spatial 'mean_position' needs FilterInputs.screen_offset (the buffers' screen feature)")
        col, cvar, feat, coef, theta0 = planar_inputs(inputs, theta, config)
        out = np.empty((h, w, 3), np.float32)
        run(_filter_direct, h, col, cvar, feat, coef, theta0, lam, _planar(inputs.screen_offset), config.radius,
            np.float32(config.exponent_cutoff), out)
        return out
    return _run_bilateral(_pack_inputs(inputs, theta, lam, config), config.radius, cutoff=config.exponent_cutoff)


def bilateral(col: np.ndarray, cvar: np.ndarray, feat: np.ndarray, coef: np.ndarray, theta0: np.ndarray,
              lam: np.ndarray, radius: int, *, tile: tuple[int, int] | None = None,
              band_h: int = BAND_H, color_distance: str = "linear") -> np.ndarray:
    """The "bilateral" filter from planar inputs: (H, W, 3) float32.

    col/cvar (3, H, W), feat/coef (13, H, W) (coef = θ_k / max(floor, σ²_iq) of the centre), theta0 (H, W),
    lam (H, W) the colour coefficient λ of each centre pixel; all float32 (converted otherwise).
    ``tile`` is accepted for symmetry with apply_filter and has no effect (work items are bands of
    ``band_h`` rows; the result depends on band_h, not on the thread count). ``color_distance``: see
    lbf.filter.config.FilterConfig."""
    dcol, dvar = distance_color(np.asarray(col, np.float32), np.asarray(cvar, np.float32), color_distance)
    return _run_bilateral(_pack(col, dvar, feat, coef, theta0, lam, None if color_distance == "linear" else dcol),
                          radius, band_h)


_LOG2E64 = 1.4426950408889634


def nlm(col: np.ndarray, cvar: np.ndarray, feat: np.ndarray, coef: np.ndarray, theta0: np.ndarray,
        theta_nlm: np.ndarray, radius: int, patch_r: int, *, band_h: int = BAND_H) -> np.ndarray:
    """The "nlm" filter from planar inputs (as ``bilateral``, with θ_nlm (H, W) in place of λ and the patch
    radius): (H, W, 3) float32. The result depends on band_h, not on the thread count."""
    f32 = np.float32
    return _run_nlm(*(np.ascontiguousarray(a, dtype=f32) for a in (col, cvar, feat, coef, theta0, theta_nlm)),
                    radius, patch_r, band_h)


def _cutoff2(cutoff: float) -> np.float32:
    """The exponent cutoff in the base-2 exponents of the bilateral kernel."""
    return _CUTOFF2 if cutoff == EXPONENT_CUTOFF else np.float32(cutoff * _LOG2E64)


def _pack(col, cvar, feat, coef, theta0, lam, dcol=None, cutoff: float = EXPONENT_CUTOFF) -> np.ndarray:
    """(_NCH, H, W) float32: the per-pixel channels of the bilateral kernel (_F.._D), the exponent factors times
    log2(e). ``cvar`` is the colour term's variance, ``dcol`` the colour it compares (None: ``col``),
    ``cutoff`` the exponent cutoff (FilterConfig.exponent_cutoff)."""
    h, w = theta0.shape
    pk = np.empty((_NCH, h, w), np.float32)
    pk[_F:_F + FEATURE_CHANNELS] = feat
    np.multiply(coef, np.float32(_LOG2E64), out=pk[_K:_K + FEATURE_CHANNELS], casting="unsafe")
    pk[_C:_C + 3] = col
    pk[_V:_V + 3] = cvar
    np.multiply(theta0, np.float32(_LOG2E64), out=pk[_T], casting="unsafe")
    np.multiply(lam, np.float32(_LOG2E64), out=pk[_L], casting="unsafe")
    pk[_M] = _cutoff2(cutoff)
    pk[_D:_D + 3] = col if dcol is None else dcol
    return pk


@njit(cache=True, nogil=True, error_model="numpy")  # no fastmath: the same roundings as the numpy path
def _pack_rows(start, stop, feat, fvar, col, cvar, theta, lam, floor, cutoff2, pk):
    """Rows [start, stop) of the bilateral kernel's packed channels pk (_NCH, H, W) from the HWC inputs
    feat/fvar (H, W, 13), col/cvar (H, W, 3), theta (H, W, K), lam (H, W), all float32: features; their
    coefficients θ_group / max(floor, σ²) · log2(e), each step rounded to float32 as planar_inputs and
    _pack do (so the bits are theirs); colour and its variance; θ0·log2(e); λ·log2(e); the exponent limit.
    The compared colour (_D) is left to the caller (distance_color)."""
    w = pk.shape[2]
    for y in range(start, stop):
        # channel-outer: each output row is written contiguously
        for q in range(FEATURE_CHANNELS):
            t = _THETA_OF_CHANNEL[q]
            fo, ko = pk[_F + q, y], pk[_K + q, y]
            for x in range(w):
                fo[x] = feat[y, x, q]
                ko[x] = _coefficient(fvar[y, x, q], theta[y, x, t], floor) * _LOG2E
        for c3 in range(3):
            co, vo = pk[_C + c3, y], pk[_V + c3, y]
            for x in range(w):
                co[x] = col[y, x, c3]
                vo[x] = cvar[y, x, c3]
        to, lo, mo, lr = pk[_T, y], pk[_L, y], pk[_M, y], lam[y]
        for x in range(w):
            to[x] = theta[y, x, 0] * _LOG2E
            lo[x] = lr[x] * _LOG2E
            mo[x] = cutoff2


def _pack_inputs(inputs: FilterInputs, theta: np.ndarray, lam: np.ndarray, config: FilterConfig) -> np.ndarray:
    """_pack(*planar_inputs(...)) written straight from the HWC inputs by a threaded kernel (_pack_rows):
    the same float32 operations in the same order (bit-identical), without the ~30 planar intermediate
    channels (fresh pages: ~115 MB at 720p) and in one pass over the inputs."""
    h, w = inputs.height, inputs.width
    nf = FEATURE_CHANNELS
    if inputs.features.shape[2] != nf:
        raise ValueError(f"features have {inputs.features.shape[2]} channels, expected {nf}")
    pk = np.empty((_NCH, h, w), np.float32)
    f32 = np.float32
    feat, fvar, color, color_var = (np.ascontiguousarray(a, dtype=f32) for a in (
        inputs.features, inputs.feature_var, inputs.color, inputs.color_var))
    run(_pack_rows, h, feat, fvar, color, color_var, np.ascontiguousarray(theta, dtype=f32),
        np.ascontiguousarray(lam, dtype=f32), f32(config.feature_var_floor), _cutoff2(config.exponent_cutoff), pk)
    col, cvar = pk[_C:_C + 3], pk[_V:_V + 3]
    dcol, dvar = distance_color(col, cvar, config.color_distance)
    pk[_D:_D + 3] = dcol
    if dvar is not cvar:
        cvar[...] = dvar
    return pk


def _run_bilateral(pk: np.ndarray, radius: int, band_h: int = BAND_H, cutoff: float = EXPONENT_CUTOFF,
                   scales: tuple[float, ...] | None = None, inverse_weights: np.ndarray | None = None) -> np.ndarray:
    """The bilateral kernel on packed channels: (H, W, 3) float32, or with ``scales`` (K,) the (K, H, W, 3)
    images of the exponents times each scale, from one pass over the pairs; ``inverse_weights`` ((K, H, W)
    float32, with ``scales``) receives each pixel's 1 / Σw."""
    h, w = pk.shape[1], pk.shape[2]
    radius, band_h = int(radius), int(band_h)
    if band_h < 1:
        raise ValueError(f"band height must be >= 1, got {band_h}")
    bands = -(-h // band_h)
    k = 1 if scales is None else len(scales)
    if inverse_weights is not None and (scales is None or inverse_weights.shape != (k, h, w)
                                        or inverse_weights.dtype != np.float32):
        raise ValueError(f"inverse_weights must be float32 {(k, h, w)} (with scales)")
    # rows band_h .. band_h + radius of a band's sums: the partial sums of the rows below it
    accs = np.empty((bands, 4 * k, min(band_h + radius, h), w), np.float32)
    out = np.empty((k, h, w, 3), np.float32)
    if scales is None:
        run(_filter_bilateral, bands, pk, radius, band_h, _cutoff2(cutoff), accs)
    else:
        run(_filter_bilateral, bands, pk, radius, band_h, _cutoff2(cutoff), accs,
            tuple(np.float32(s) for s in scales))
    if inverse_weights is None:
        run(_finish_bilateral, bands, accs, band_h, radius, out)
    else:
        run(_finish_bilateral, bands, accs, band_h, radius, out, inverse_weights)
    return out[0] if scales is None else out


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


__all__ = ["apply_filter", "bilateral", "nlm", "planar_inputs", "pairs", "exp_neg_array", "exp2_neg_array",
           "BAND_H", "NLM_MAX_PATCH_RADIUS"]
