"""Numba kernels of the LWR baseline (Moon, Carr, Yoon 2014): per-pixel local regressions.

Two passes over a band of rows. Pass 1 finds, per pixel, the local basis (truncated SVD of
the window's feature differences), the second derivatives along it and the optimal
bandwidth h*. Pass 2 (after h* is smoothed outside) fits the final local linear model.
Nothing is stored per neighbour: every window is rebuilt from the images, so memory is
O(band) whatever the image size.
"""
from __future__ import annotations

import numpy as np

from lbf._numba import njit
from lbf._parallel import run

NFEAT = 9  # dx, dy, depth proxy, normal (3), texture (3)
HS = np.array([0.2, 0.4, 0.6, 0.8, 1.0])


@njit(cache=True)
def _chol_solve(m: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve m x = b for SPD m (p, p) and b (p, k) by Cholesky; m is overwritten. Returns x (p, k)."""
    p = m.shape[0]
    for j in range(p):
        s = m[j, j]
        for k in range(j):
            s -= m[j, k] * m[j, k]
        if s < 1e-300:  # ridge keeps this from happening; guard against round-off anyway
            s = 1e-300
        d = np.sqrt(s)
        m[j, j] = d
        for i in range(j + 1, p):
            s2 = m[i, j]
            for k in range(j):
                s2 -= m[i, k] * m[j, k]
            m[i, j] = s2 / d
    x = b.copy()
    kk = b.shape[1]
    for c in range(kk):
        for i in range(p):
            s = x[i, c]
            for k in range(i):
                s -= m[i, k] * x[k, c]
            x[i, c] = s / m[i, i]
        for i in range(p - 1, -1, -1):
            s = x[i, c]
            for k in range(i + 1, p):
                s -= m[k, i] * x[k, c]
            x[i, c] = s / m[i, i]
    return x


@njit(cache=True)
def _window(y: int, x: int, radius: int, color: np.ndarray, cvar: np.ndarray, world: np.ndarray,
            wvar: np.ndarray, feat: np.ndarray, fvar: np.ndarray):
    """Normalised feature differences of the window around (y, x).

    Returns (delta (n, 9), colours (n, 3), colour variances (n,), n, centre index,
    sum of the scaled feature variances over the window).
    """
    h, w = color.shape[0], color.shape[1]
    y0, y1 = max(0, y - radius), min(h, y + radius + 1)
    x0, x1 = max(0, x - radius), min(w, x + radius + 1)
    n = (y1 - y0) * (x1 - x0)
    delta = np.zeros((n, NFEAT))
    cols = np.empty((n, 3))
    vs = np.empty(n)
    # depth proxy: projection of the world position on the window's principal axis
    # (our buffers hold no camera depth; a depth jump is the dominant world-position spread)
    wm = np.zeros(3)
    for yy in range(y0, y1):
        for xx in range(x0, x1):
            for k in range(3):
                wm[k] += world[yy, xx, k]
    wm /= n
    cov = np.zeros((3, 3))
    for yy in range(y0, y1):
        for xx in range(x0, x1):
            for a in range(3):
                da = world[yy, xx, a] - wm[a]
                for b in range(3):
                    cov[a, b] += da * (world[yy, xx, b] - wm[b])
    _, evec = np.linalg.eigh(cov)
    axis = evec[:, 2].copy()
    ic = 0
    i = 0
    dmean = 0.0
    fmean = np.zeros(6)
    for yy in range(y0, y1):
        for xx in range(x0, x1):
            if yy == y and xx == x:
                ic = i
            d = 0.0
            for k in range(3):
                d += axis[k] * world[yy, xx, k]
            delta[i, 2] = d
            dmean += d
            for k in range(6):
                delta[i, 3 + k] = feat[yy, xx, k]
                fmean[k] += feat[yy, xx, k]
            for k in range(3):
                cols[i, k] = color[yy, xx, k]
            vs[i] = cvar[yy, xx]
            delta[i, 0] = (xx - x) / radius
            delta[i, 1] = (yy - y) / radius
            i += 1
    dmean /= n
    fmean /= n
    # scales: 1 / max(max deviation from the window mean, 0.01), per feature group
    dmax = 0.0
    nmax = 0.0
    tmax = 0.0
    for j in range(n):
        dd = abs(delta[j, 2] - dmean)
        if dd > dmax:
            dmax = dd
        sn = 0.0
        st = 0.0
        for k in range(3):
            sn += (delta[j, 3 + k] - fmean[k]) ** 2
            st += (delta[j, 6 + k] - fmean[3 + k]) ** 2
        if sn > nmax:
            nmax = sn
        if st > tmax:
            tmax = st
    sd = 1.0 / max(dmax, 0.01)
    sn = 1.0 / max(np.sqrt(nmax), 0.01)
    st = 1.0 / max(np.sqrt(tmax), 0.01)
    cd = delta[ic, 2]
    cf = delta[ic, 3:].copy()
    errsum = 0.0
    i = 0
    for yy in range(y0, y1):
        for xx in range(x0, x1):
            delta[i, 2] = (delta[i, 2] - cd) * sd
            for k in range(3):
                delta[i, 3 + k] = (delta[i, 3 + k] - cf[k]) * sn
                delta[i, 6 + k] = (delta[i, 6 + k] - cf[3 + k]) * st
            dv = 0.0
            for k in range(3):
                dv += axis[k] * axis[k] * wvar[yy, xx, k]
            errsum += dv * sd * sd
            for k in range(3):
                errsum += fvar[yy, xx, k] * sn * sn + fvar[yy, xx, 3 + k] * st * st
            i += 1
    return delta, cols, vs, n, ic, errsum


@njit(cache=True)
def _basis(delta: np.ndarray, errsum: float):
    """Truncated SVD of sum(delta delta^T): returns (T (9, 9) with the kept columns first, rank d)."""
    a = delta.T @ delta
    ev, evec = np.linalg.eigh(a)
    order = np.argsort(ev)[::-1]  # eigh is ascending; the rank rule needs descending
    tb = np.empty((NFEAT, NFEAT))
    sv = np.empty(NFEAT)
    for i in range(NFEAT):
        tb[:, i] = evec[:, order[i]]
        sv[i] = np.sqrt(max(ev[order[i]], 0.0))  # singular values of the n x 9 data matrix
    err_norm = np.sqrt(errsum) / (0.5 * np.sqrt(NFEAT))
    d = 0
    for i in range(NFEAT):
        if sv[i] > 0.01 + 2.0 * err_norm or i < 2:
            d = i + 1
        else:
            break
    return tb, d


@njit(cache=True)
def _project(delta: np.ndarray, tb: np.ndarray, d: int) -> np.ndarray:
    n = delta.shape[0]
    z = np.zeros((n, d))
    for j in range(n):
        for i in range(d):
            s = 0.0
            for k in range(NFEAT):
                s += delta[j, k] * tb[k, i]
            z[j, i] = s
    return z


@njit(cache=True)
def _second_derivatives(z: np.ndarray, cols: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """|d^2 colour / dz_i^2| from a weighted quadratic fit [1, z, z^2] (Epanechnikov, h = 1)."""
    n, d = z.shape
    p = 1 + 2 * d
    m = np.zeros((p, p))
    rhs = np.zeros((p, 3))
    xr = np.empty(p)
    for j in range(n):
        wgt = 1.0
        for i in range(d):
            wgt *= max(0.0, 1.0 - z[j, i] * z[j, i])
        if wgt <= 0.0:
            continue
        wgt /= max(vs[j], 1.0)
        xr[0] = 1.0
        for i in range(d):
            xr[1 + i] = z[j, i]
            xr[1 + d + i] = z[j, i] * z[j, i]
        for a in range(p):
            wa = wgt * xr[a]
            for b in range(p):
                m[a, b] += wa * xr[b]
            for c in range(3):
                rhs[a, c] += wa * cols[j, c]
    for a in range(p):
        m[a, a] += 1e-3
    coef = _chol_solve(m, rhs)
    hess = np.empty(d)
    for i in range(d):
        hess[i] = 2.0 * (abs(coef[1 + d + i, 0]) + abs(coef[1 + d + i, 1]) + abs(coef[1 + d + i, 2])) / 3.0
    return hess


@njit(cache=True)
def _linear_fit(z: np.ndarray, cols: np.ndarray, vs: np.ndarray, ic: int, hess: np.ndarray, h: float,
                want_color: bool):
    """Weighted local linear fit [1, z] at bandwidth h.

    Returns (estimate (3,), variance sum l_j^2 v_j, bias sum l_j * 0.5 sum_i H_i z_ji^2).
    """
    n, d = z.shape
    q = 1 + d
    bw = np.empty(d)
    for i in range(d):
        bw[i] = h / np.sqrt(abs(hess[i]) + 0.16)
    gc = (cols[ic, 0] + cols[ic, 1] + cols[ic, 2]) / 3.0
    sc = np.sqrt(vs[ic])
    wts = np.zeros(n)
    m = np.zeros((q, q))
    xr = np.empty(q)
    for j in range(n):
        gj = (cols[j, 0] + cols[j, 1] + cols[j, 2]) / 3.0
        if abs(gc - gj) > 3.0 * (np.sqrt(vs[j]) + sc) + 0.005:
            continue
        wgt = 1.0
        for i in range(d):
            u = z[j, i] / bw[i]
            wgt *= max(0.0, 1.0 - u * u)
        if wgt <= 0.0:
            continue
        wts[j] = wgt
        xr[0] = 1.0
        for i in range(d):
            xr[1 + i] = z[j, i]
        for a in range(q):
            for b in range(q):
                m[a, b] += wgt * xr[a] * xr[b]
    for a in range(q):
        m[a, a] += 1e-4
    e1 = np.zeros((q, 1))
    e1[0, 0] = 1.0
    u1 = _chol_solve(m, e1)  # l_j = w_j * u1^T x_j (the intercept's smoother row)
    est = np.zeros(3)
    var = 0.0
    bias = 0.0
    for j in range(n):
        if wts[j] <= 0.0:
            continue
        lj = u1[0, 0]
        quad = 0.0
        for i in range(d):
            lj += u1[1 + i, 0] * z[j, i]
            quad += hess[i] * z[j, i] * z[j, i]
        lj *= wts[j]
        var += lj * lj * vs[j]
        bias += lj * 0.5 * quad
        if want_color:
            for c in range(3):
                est[c] += lj * cols[j, c]
    return est, var, bias


@njit(cache=True)
def _optimal_h(hs: np.ndarray, var: np.ndarray, bias: np.ndarray, d: int, spp: float) -> float:
    """h* from least-squares fits n var(h) = a0 + a1 h^-d and bias(h) = c0 + c1 h^2, clamped to [0.01, 1]."""
    k = hs.shape[0]
    xv = np.empty(k)
    yv = np.empty(k)
    xb = np.empty(k)
    for i in range(k):
        xv[i] = hs[i] ** (-d)
        yv[i] = spp * var[i]
        xb[i] = hs[i] * hs[i]
    a1 = _slope(xv, yv)
    c1 = _slope(xb, bias)
    if a1 <= 0.0:  # variance does not fall with h (converged input): smallest bandwidth
        return 0.01
    den = 4.0 * c1 * c1 * spp
    if den <= 1e-300:
        return 1.0
    hstar = (d * a1 / den) ** (1.0 / (d + 4))
    return min(max(hstar, 0.01), 1.0)


@njit(cache=True)
def _slope(x: np.ndarray, y: np.ndarray) -> float:
    mx = x.mean()
    my = y.mean()
    sxy = 0.0
    sxx = 0.0
    for i in range(x.shape[0]):
        sxy += (x[i] - mx) * (y[i] - my)
        sxx += (x[i] - mx) ** 2
    return sxy / sxx if sxx > 0 else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _pass1_items(start: int, stop: int, r0: int, radius: int, spp, color, cvar, world, wvar, feat, fvar,
                 hstar, bases, ranks, hesses) -> None:
    """Pixels [start, stop) (row-major from row r0) of lwr_pass1 into its output arrays."""
    w = color.shape[1]
    for idx in range(start, stop):
        ry = idx // w
        x = idx % w
        y = r0 + ry
        delta, cols, vs, n, ic, errsum = _window(y, x, radius, color, cvar, world, wvar, feat, fvar)
        tb, d = _basis(delta, errsum)
        z = _project(delta, tb, d)
        hess = _second_derivatives(z, cols, vs)
        var = np.empty(HS.shape[0])
        bias = np.empty(HS.shape[0])
        for k in range(HS.shape[0]):
            _, var[k], bias[k] = _linear_fit(z, cols, vs, ic, hess, HS[k], False)
        hstar[ry, x] = _optimal_h(HS, var, bias, d, spp[y, x])
        bases[ry, x] = tb
        ranks[ry, x] = d
        hesses[ry, x, :d] = hess


def lwr_pass1(r0: int, r1: int, radius: int, spp, color, cvar, world, wvar, feat, fvar):
    """``spp``: (H, W) float64 per-pixel sample counts. Per pixel of rows [r0, r1): (h* (rows, W) before smoothing, basis (rows, W, 9, 9),
    local rank (rows, W) int64, second derivatives (rows, W, 9)). Pixels shared by threads (lbf._parallel)."""
    w = color.shape[1]
    rows = r1 - r0
    hstar = np.empty((rows, w))
    bases = np.empty((rows, w, NFEAT, NFEAT))
    ranks = np.empty((rows, w), np.int64)
    hesses = np.zeros((rows, w, NFEAT))
    run(_pass1_items, rows * w, r0, radius, spp, color, cvar, world, wvar, feat, fvar, hstar, bases, ranks, hesses)
    return hstar, bases, ranks, hesses


@njit(cache=True, nogil=True, error_model="numpy")
def _pass2_items(start: int, stop: int, r0: int, off: int, radius: int, hstar, bases, ranks, hesses,
                 color, cvar, world, wvar, feat, fvar, out) -> None:
    """Pixels [start, stop) (row-major from row r0) of lwr_pass2 into out."""
    w = color.shape[1]
    for idx in range(start, stop):
        ry = idx // w
        x = idx % w
        y = r0 + ry
        delta, cols, vs, n, ic, errsum = _window(y, x, radius, color, cvar, world, wvar, feat, fvar)
        k = y - off
        d = ranks[k, x]
        z = _project(delta, bases[k, x], d)
        est, _, _ = _linear_fit(z, cols, vs, ic, hesses[k, x, :d].copy(), hstar[k, x], True)
        for c in range(3):
            out[ry, x, c] = max(est[c], 0.0)


def lwr_pass2(r0: int, r1: int, off: int, radius: int, hstar, bases, ranks, hesses,
              color, cvar, world, wvar, feat, fvar):
    """Final fit of rows [r0, r1) with the smoothed h*; row y of the image is row y - off of the
    pass-1 arrays. Returns colour (rows, W, 3) float32, clamped >= 0."""
    w = color.shape[1]
    rows = r1 - r0
    out = np.empty((rows, w, 3), np.float32)
    run(_pass2_items, rows * w, r0, off, radius, hstar, bases, ranks, hesses, color, cvar, world, wvar, feat, fvar, out)
    return out
