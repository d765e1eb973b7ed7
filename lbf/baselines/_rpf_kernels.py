"""Numba kernels of the RPF baseline (Sen & Darabi 2012): one filtering iteration over all pixels.

Per pixel: gather the pixel's samples and Gaussian-distributed neighbour samples, drop
neighbours whose first-hit features differ (clustering), z-score the gathered set, estimate
mutual-information dependencies of colour and features on the random parameters vs screen
position, and cross-bilateral filter every sample of the pixel. Randomness comes from a
counter-based hash of (seed, iteration, pixel), so results do not depend on thread scheduling.

Samples are handed in packed, ``rec`` (H, W, S, ND) float32 with the dimensions in the order
screen (2), original colour (3), features (12: world, normal, texture1, texture2), random
parameters (R), so that one gathered sample is one contiguous row (the kernel is bound by
memory access, not arithmetic).
"""
from __future__ import annotations

import math

import numpy as np

from lbf._numba import njit
from lbf._parallel import run

NBINS = 10
P0, C0, F0 = 0, 2, 5  # first index of screen, colour and feature dimensions in a record
NF = 12
R0 = F0 + NF  # first random parameter
# feature component offsets inside the 12 features
WORLD0, NORMAL0, TEX10, TEX20 = 0, 3, 6, 9
NCLUSTER = 9  # world, normal, texture1: the first-hit features clustering looks at


@njit(cache=True)
def _mix(x: np.uint64) -> np.uint64:
    """splitmix64 finaliser."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@njit(cache=True)
def _next(state: np.ndarray) -> float:
    """Uniform [0, 1) from the uint64 counter in state[0]."""
    state[0] += np.uint64(0x9E3779B97F4A7C15)
    z = _mix(state[0])
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _alias_table(p: np.ndarray):
    """Walker alias table of the discrete distribution p (sums to 1): (prob (K,), alias (K,))."""
    k = p.shape[0]
    prob = p * k
    alias = np.arange(k)
    small = np.empty(k, np.int64)
    large = np.empty(k, np.int64)
    ns = 0
    nl = 0
    for i in range(k):
        if prob[i] < 1.0:
            small[ns] = i
            ns += 1
        else:
            large[nl] = i
            nl += 1
    while ns > 0 and nl > 0:
        ns -= 1
        sm = small[ns]
        lg = large[nl - 1]
        alias[sm] = lg
        prob[lg] -= 1.0 - prob[sm]
        if prob[lg] < 1.0:
            nl -= 1
            small[ns] = lg
            ns += 1
    for i in range(ns):
        prob[small[i]] = 1.0
    for i in range(nl):
        prob[large[i]] = 1.0
    return prob, alias


@njit(cache=True)
def _draw(prob: np.ndarray, alias: np.ndarray, u: float) -> int:
    """An index drawn from the alias table with one uniform u in [0, 1)."""
    k = prob.shape[0]
    v = u * k
    i = min(int(v), k - 1)
    return i if v - i < prob[i] else alias[i]


@njit(cache=True)
def _mi_batch(q: np.ndarray, n: int, a: int, bs: np.ndarray, nb: int, joints: np.ndarray,
              clogc: np.ndarray, out: np.ndarray) -> None:
    """out[i] = mutual information (nats) of binned dimension a with dimension bs[i], i < nb.

    q (cap, ND) uint8 bins 0..NBINS-1, rows are gathered samples. One pass over the rows fills
    all nb joint histograms; MI = (sum c_ab log c_ab - sum c_a log c_a - sum c_b log c_b
    + n log n) / n with c log c of integer counts looked up in ``clogc``.
    """
    joints[:nb] = 0
    for j in range(n):
        base = q[j, a] * NBINS
        for i in range(nb):
            joints[i, base + q[j, bs[i]]] += 1
    ca = np.zeros(NBINS, np.int64)
    cb = np.zeros(NBINS, np.int64)
    for i in range(nb):
        ca[:] = 0
        cb[:] = 0
        acc = 0.0
        for u in range(NBINS):
            for v in range(NBINS):
                c = joints[i, u * NBINS + v]
                ca[u] += c
                cb[v] += c
                acc += clogc[c]
        for u in range(NBINS):
            acc -= clogc[ca[u]] + clogc[cb[u]]
        out[i] = max((acc + clogc[n]) / n, 0.0)


def rpf_iteration(t: int, box: int, count_div: float, sample_fraction: float, sigma2: float, seed: int,
                  rec, prev, out_wrc, out_alpha):
    """One RPF iteration: returns the filtered colours (H, W, S, 3) float64 (clamped per pixel).

    ``rec`` (H, W, S, ND) float32 packed records (original colours: statistics); ``prev``
    (H, W, S, 3) the previous iteration's colours (averaged). Writes the pixel's colour dependency
    on the random parameters W^r_c (mean over channels) into ``out_wrc`` (H, W) and the colour
    weights alpha into ``out_alpha`` (H, W, 3). Rows shared by threads (lbf._parallel).
    """
    h, w, s = rec.shape[:3]
    out = np.empty((h, w, s, 3))
    run(_iteration_rows, h, t, box, count_div, sample_fraction, sigma2, seed, rec, prev, out_wrc, out_alpha, out)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _iteration_rows(row0: int, row1: int, t: int, box: int, count_div: float, sample_fraction: float, sigma2: float,
                    seed: int, rec, prev, out_wrc, out_alpha, out) -> None:
    """Rows [row0, row1) of rpf_iteration (see there) into out (H, W, S, 3), out_wrc and out_alpha."""
    h, w, s, nd = rec.shape
    nr = nd - R0
    half = box // 2
    sig_p = max(1.0, (box - 1) / 4.0)
    m_want = int(box * box * s / count_div * sample_fraction)
    cap = s + m_want
    tf = 1.3 + 0.05 * t
    # rounding each coordinate of N(0, sig_p^2 I) gives independent discrete offsets; restricting them
    # to the box is the same as rejecting draws outside it. pmf[i]: P(offset = i - half).
    pmf = np.empty(2 * half + 1)
    for i in range(2 * half + 1):
        lo = (i - half - 0.5) / (sig_p * np.sqrt(2.0))
        hi = (i - half + 0.5) / (sig_p * np.sqrt(2.0))
        pmf[i] = 0.5 * (math.erf(hi) - math.erf(lo))
    prob, alias = _alias_table(pmf / pmf.sum())
    clogc = np.zeros(cap + 1)
    for c in range(1, cap + 1):
        clogc[c] = c * np.log(c)
    for y in range(row0, row1):
        # per-row work buffers, reused across the row's pixels
        gy = np.empty(cap, np.int64)
        gx = np.empty(cap, np.int64)
        gs = np.empty(cap, np.int64)
        taken = np.zeros((2 * half + 1, 2 * half + 1), np.int64)  # an even box still spans |d| <= box // 2
        start = np.zeros((2 * half + 1, 2 * half + 1), np.int64)
        z = np.empty((cap, nd), np.float32)
        q = np.empty((cap, nd), np.uint8)
        mean = np.empty(nd)
        sdev = np.empty(nd)
        const = np.zeros(nd, np.bool_)
        za = np.empty((cap, 3 + NF))
        pc = np.empty((cap, 3))
        wdim = np.empty(3 + NF)
        joints = np.empty((nd, NBINS * NBINS), np.int64)
        bs = np.empty(nd, np.int64)
        mi = np.empty(nd)
        state = np.zeros(1, np.uint64)
        mu = np.zeros(NCLUSTER)
        sd = np.zeros(NCLUSTER)
        for x in range(w):
            state[0] = _mix(np.uint64(seed) * np.uint64(0x100000001B3) + np.uint64((t * h + y) * w + x + 1))
            # 1. gather: own samples, then neighbours ~ N(0, sig_p^2) in the box, at most s per pixel
            n = 0
            for si in range(s):
                gy[n] = y
                gx[n] = x
                gs[n] = si
                for d in range(nd):
                    z[n, d] = rec[y, x, si, d]
                n += 1
            mu[:] = 0.0
            sd[:] = 0.0
            for si in range(s):
                for k in range(NCLUSTER):
                    mu[k] += rec[y, x, si, F0 + k]
            mu /= s
            for si in range(s):
                for k in range(NCLUSTER):
                    sd[k] += (rec[y, x, si, F0 + k] - mu[k]) ** 2
            for k in range(NCLUSTER):
                sd[k] = np.sqrt(sd[k] / max(s - 1, 1))
            taken[:, :] = 0
            drawn = 0
            attempts = 0
            while drawn < m_want and attempts < 4 * m_want + 64:
                attempts += 1
                dx = _draw(prob, alias, _next(state)) - half
                dy = _draw(prob, alias, _next(state)) - half
                if dx == 0 and dy == 0:
                    continue
                yy = y + dy
                xx = x + dx
                if yy < 0 or yy >= h or xx < 0 or xx >= w:
                    continue
                by = dy + half
                bx = dx + half
                if taken[by, bx] >= s:
                    continue
                if taken[by, bx] == 0:
                    start[by, bx] = int(_next(state) * s)
                si = (start[by, bx] + taken[by, bx]) % s
                taken[by, bx] += 1
                drawn += 1
                # 2. clustering on first-hit features (world position: 50 sigma)
                keep = True
                for k in range(NCLUSTER):
                    diff = abs(rec[yy, xx, si, F0 + k] - mu[k])
                    lim = (50.0 if k < NORMAL0 else 3.0) * sd[k]
                    if diff > lim and not (diff < 0.1 and sd[k] < 0.1):
                        keep = False
                        break
                if keep:
                    gy[n] = yy
                    gx[n] = xx
                    gs[n] = si
                    for d in range(nd):
                        z[n, d] = rec[yy, xx, si, d]
                    n += 1
            # 3. z-scores over the gathered set (std with n-1, floored) and their histogram bins
            mean[:] = 0.0
            sdev[:] = 0.0
            for j in range(n):
                for d in range(nd):
                    mean[d] += z[j, d]
            mean /= n
            for j in range(n):
                for d in range(nd):
                    sdev[d] += (z[j, d] - mean[d]) ** 2
            for d in range(nd):
                sdev[d] = np.sqrt(sdev[d] / max(n - 1, 1))
                const[d] = sdev[d] < 1e-5  # a constant dimension has zero MI with anything: skip it
                sdev[d] = 1.0 / max(sdev[d], 1e-5)
            for j in range(n):
                for d in range(nd):
                    zz = (z[j, d] - mean[d]) * sdev[d]
                    z[j, d] = zz
                    b = int(np.floor(zz + 0.5)) + NBINS // 2
                    q[j, d] = min(max(b, 0), NBINS - 1)
            # 4. dependencies by mutual information
            dr_c = np.zeros(3)
            dp_c = np.zeros(3)
            df_c = np.zeros(NF)
            for k in range(3):
                if const[C0 + k]:
                    continue
                nb = 0
                for d in range(nd):
                    if d < C0 + 3 and d >= C0:
                        continue
                    if not const[d]:
                        bs[nb] = d
                        nb += 1
                _mi_batch(q, n, C0 + k, bs, nb, joints, clogc, mi)
                for i in range(nb):
                    d = bs[i]
                    if d >= R0:
                        dr_c[k] += mi[i]
                    elif d < C0:
                        dp_c[k] += mi[i]
                    else:
                        df_c[d - F0] += mi[i]
            alpha = np.empty(3)
            wrc = 0.0
            for k in range(3):
                wk = dr_c[k] / (dr_c[k] + dp_c[k] + 1e-5)
                wrc += wk / 3.0
                alpha[k] = max(1.0 - 4.0 * tf * wk, 0.0)
            total_c = dr_c.sum() + dp_c.sum() + df_c.sum() + 1e-5
            beta = np.zeros(NF)
            for l in range(NF):
                if const[F0 + l] or df_c[l] == 0.0:
                    continue
                nb = 0
                for d in range(nd):
                    if (d < C0 or d >= R0) and not const[d]:
                        bs[nb] = d
                        nb += 1
                _mi_batch(q, n, F0 + l, bs, nb, joints, clogc, mi)
                drf = 0.0
                dpf = 0.0
                for i in range(nb):
                    if bs[i] >= R0:
                        drf += mi[i]
                    else:
                        dpf += mi[i]
                wrf = drf / (drf + dpf + 1e-5)
                beta[l] = df_c[l] / total_c * max(1.0 - tf * wrf, 0.0)
                if TEX10 <= l < TEX20:
                    beta[l] *= 25.0
                elif NORMAL0 <= l < TEX10:
                    beta[l] *= 10.0
            out_wrc[y, x] = wrc
            for k in range(3):
                out_alpha[y, x, k] = alpha[k]
            # 5. cross-bilateral filter of each own sample over the gathered set:
            # w_ij = exp(-s_t sum_d wdim_d (z_id - z_jd)^2) over the dimensions with a weight
            st = (1.0 + 0.05 * t) / sigma2 * (1.0 - wrc) ** 2
            na = 0
            for k in range(3):
                if alpha[k] > 0.0:
                    wdim[na] = np.sqrt(st * alpha[k])
                    for j in range(n):
                        za[j, na] = wdim[na] * z[j, C0 + k]
                    na += 1
            for l in range(NF):
                if beta[l] > 0.0:
                    wdim[na] = np.sqrt(st * beta[l])
                    for j in range(n):
                        za[j, na] = wdim[na] * z[j, F0 + l]
                    na += 1
            for j in range(n):
                for k in range(3):
                    pc[j, k] = prev[gy[j], gx[j], gs[j], k]
            for i in range(s):  # own samples are entries 0..s-1
                a0 = 0.0
                a1 = 0.0
                a2 = 0.0
                wsum = 0.0
                for j in range(n):
                    e = 0.0
                    for d in range(na):
                        dd = za[i, d] - za[j, d]
                        e += dd * dd
                    if e > 40.0:  # weight < 5e-18: skip the exp (the kernel's hot spot)
                        continue
                    wij = np.exp(-e)
                    wsum += wij
                    a0 += wij * pc[j, 0]
                    a1 += wij * pc[j, 1]
                    a2 += wij * pc[j, 2]
                out[y, x, i, 0] = a0 / wsum
                out[y, x, i, 1] = a1 / wsum
                out[y, x, i, 2] = a2 / wsum
            # 6. clamp each filtered sample from above at mean + 0.5 std of its pixel's original samples
            # (statistics of the filtered samples themselves would cut ~0.2 std of energy per iteration)
            for k in range(3):
                m = 0.0
                for i in range(s):
                    m += rec[y, x, i, C0 + k]
                m /= s
                v = 0.0
                for i in range(s):
                    v += (rec[y, x, i, C0 + k] - m) ** 2
                lim = m + 0.5 * np.sqrt(v / max(s - 1, 1))
                for i in range(s):
                    if out[y, x, i, k] > lim:
                        out[y, x, i, k] = lim
