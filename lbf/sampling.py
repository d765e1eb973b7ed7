"""Adaptive sampling decisions: where the next samples go (pure numpy, no renderer).

The loop (lbf.datagen.adaptive) renders an initial uniform pass, then per iteration asks
a *strategy* for a per-pixel weight map and hands it to ``allocate``, which turns it
into even per-pixel sample counts that spend the iteration's budget exactly.

Strategies (``STRATEGIES`` plus every method of lbf.methods.METHODS that has an
``error_estimate``, e.g. ``lbf``, ``sure``, and GEM/RDFC/AMLD when they provide one):

- ``uniform``: every pixel the same share (a uniform render, done progressively);
- ``threshold``: filter-free, after Blender Cycles' adaptive sampling: a pixel is
  converged when sum_c |I_c - A_c| / (1e-4 + sqrt(sum_c I_c)) < threshold, I the pixel
  mean and A the mean of half of its samples; unconverged pixels are dilated by one
  pixel and share the new samples equally; converged ones get samples only when every
  unconverged pixel has reached the per-pixel maximum;
- a method name: the method's own ``error_estimate(buffers)`` (expected relative squared
  error of its output), clipped at a quantile of the image (``clip_error``) so that a few
  pixels of extreme estimated error (fireflies, highlights) do not take the whole budget, then
  box-smoothed so one noisy estimate does not starve its neighbours.
"""
from __future__ import annotations

from typing import Any, Iterable

import numpy as np
from scipy.ndimage import maximum_filter, uniform_filter

from lbf import channels as ch
from lbf.buffers import PixelBuffers, buffers_from_arrays
from lbf.errors import UsageError
from lbf.metrics import RELMSE_EPSILON

UNIFORM = "uniform"
THRESHOLD = "threshold"
#: Strategies that need no denoiser.
STRATEGIES: tuple[str, ...] = (UNIFORM, THRESHOLD)
#: Allocation rules of ``allocate``: new samples proportional to the weights, or the final counts that
#: minimise the expected error sum (``optimal_targets``).
PROPORTIONAL = "proportional"
SQRT = "sqrt"
ALLOCATIONS: tuple[str, ...] = (PROPORTIONAL, SQRT)


#: Cycles' default adaptive-sampling noise threshold.
DEFAULT_THRESHOLD = 0.01
#: Weight of a converged pixel in the threshold strategy (only used once the others are full).
_CONVERGED_WEIGHT = 1e-6


def strategy_names() -> list[str]:
    """Every accepted strategy: uniform, threshold and the methods that estimate their own error."""
    from lbf.methods import METHODS, has_error_estimate, method_class

    names = list(STRATEGIES)
    for name in METHODS:
        try:
            if has_error_estimate(method_class(name)):
                names.append(name)
        except ImportError:  # an optional method whose dependency is missing
            continue
    return names


def check_strategy(name: str) -> str:
    """``name`` if it is a strategy, else UsageError listing the accepted ones."""
    from lbf.methods import METHODS, has_error_estimate, method_class

    if name in STRATEGIES:
        return name
    if name in METHODS:
        try:
            ok = has_error_estimate(method_class(name))
        except ImportError as exc:
            raise UsageError(f"--adaptive {name}: the method cannot be loaded ({exc})") from None
        if ok:
            return name
        raise UsageError(f"--adaptive {name}: method {name!r} has no error estimate; "
                         f"choose one of {', '.join(strategy_names())}")
    raise UsageError(f"unknown --adaptive strategy {name!r}; choose one of {', '.join(strategy_names())}")


def relative_error(abs_sq_error: np.ndarray, image: np.ndarray, eps: float = RELMSE_EPSILON) -> np.ndarray:
    """(H, W, 3) absolute squared errors -> (H, W) float32 mean over RGB of err / (image^2 + eps)."""
    e = np.asarray(abs_sq_error, np.float64) / (np.asarray(image, np.float64) ** 2 + eps)
    return np.nan_to_num(np.maximum(e, 0.0).mean(axis=-1), nan=0.0, posinf=0.0).astype(np.float32)


def cycles_error(buffers: PixelBuffers) -> np.ndarray:
    """Cycles' per-pixel convergence metric (H, W) float32: sum_c|I - A| / (1e-4 + sqrt(sum_c I)).

    I is the pixel mean over all samples, A the mean of its second half (``half1``).
    """
    i = buffers[ch.COLOR].mean.astype(np.float64)
    a = buffers[ch.COLOR].half1.astype(np.float64)
    return (np.abs(i - a).sum(-1) / (1e-4 + np.sqrt(np.maximum(i.sum(-1), 0.0)))).astype(np.float32)


class ThresholdSampler:
    """The filter-free baseline (Cycles-style noise threshold); also a rough error estimate of the noisy mean."""

    name = THRESHOLD

    def __init__(self, threshold: float = DEFAULT_THRESHOLD) -> None:
        if not threshold > 0:
            raise UsageError(f"threshold must be > 0, got {threshold}")
        self.threshold = float(threshold)

    def error_estimate(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W) relative squared error of the *unfiltered* mean: half-buffer variance / (mean^2 + eps)."""
        c = buffers[ch.COLOR]
        var = (c.half0.astype(np.float64) - c.half1.astype(np.float64)) ** 2 / 4.0
        return relative_error(var, c.mean)

    def weights(self, buffers: PixelBuffers) -> np.ndarray:
        """1 where unconverged (dilated by one pixel), a tiny weight elsewhere."""
        unconverged = maximum_filter(cycles_error(buffers) >= self.threshold, size=3, mode="nearest")
        return np.where(unconverged, 1.0, _CONVERGED_WEIGHT).astype(np.float64)


#: Quantile of the error map at which a method strategy's estimate is clipped (``clip_error``).
DEFAULT_CLIP_QUANTILE = 0.9


def clip_error(error: np.ndarray, quantile: float | None = DEFAULT_CLIP_QUANTILE) -> np.ndarray:
    """(H, W) float64 error map with every value above its ``quantile`` (0-1) set to that quantile.

    NaN, infinite and negative values count as 0. ``quantile`` None or >= 1 only cleans the map.
    With q = 0.9 the top 10 % of the pixels share one weight, so they get equal shares of the new
    samples instead of shares proportional to an estimate that is noisiest exactly where it is
    largest. 0.9 was tuned on scenes not used for the reported tables (docs/adaptive.md,
    "Allocation"; docs/benchmarks.md, "Adaptive sampling, round 3"). A map that is 0 at more than
    the quantile's share of its pixels (SURE's often is) is clipped at the quantile of its positive
    values instead: clipping at 0 would erase it.
    """
    e = np.nan_to_num(np.maximum(np.asarray(error, np.float64), 0.0), nan=0.0, posinf=0.0)
    if quantile is None or float(quantile) >= 1.0:
        return e
    if not float(quantile) > 0.0:
        raise ValueError(f"clip quantile must be in (0, 1], got {quantile}")
    top = np.quantile(e, float(quantile))
    if top <= 0.0:
        positive = e[e > 0.0]
        if positive.size == 0:
            return e
        top = np.quantile(positive, float(quantile))
    return np.minimum(e, top)


def smooth_error(error: np.ndarray, radius: int = 2) -> np.ndarray:
    """Box-average an (H, W) error map over (2r+1)^2 pixels (edges: nearest), after clipping NaN/neg to 0."""
    e = np.nan_to_num(np.maximum(np.asarray(error, np.float64), 0.0), nan=0.0, posinf=0.0)
    return uniform_filter(e, size=2 * radius + 1, mode="nearest") if radius > 0 else e


def _block_sums(a: np.ndarray, f: int) -> np.ndarray:
    """(H, W, C) float32, H and W multiples of f -> (H/f, W/f, C) float64 sums over f x f blocks.

    Row blocks first (f contiguous slab additions), then column blocks: a few vector passes instead of
    numpy's reduction over two strided axes, which was most of the estimate's time at 256 px.
    """
    h, w, c = a.shape
    rows = a.reshape(h // f, f, w * c)
    acc = rows[:, 0].astype(np.float64)
    for i in range(1, f):
        acc += rows[:, i]
    cols = acc.reshape(h // f, w // f, f, c)
    out = cols[:, :, 0].copy()
    for j in range(1, f):
        out += cols[:, :, j]
    return out


def downsample_buffers(buffers: PixelBuffers, factor: int, keys: Iterable[str] | None = None) -> PixelBuffers:
    """The buffers of a render ``factor`` times coarser: each block of factor x factor pixels merged.

    Merging is exact for the statistics: a block's mean (and half means) is the count-weighted mean
    of its pixels, its ``var`` (variance of the mean) sum(n_i^2 var_i) / (sum n_i)^2, its count the
    sum of the counts. The image is edge-padded to a multiple of ``factor``. Per-sample records are
    dropped. ``keys``: merge only these ``feature.stat`` statistics (partial buffers, as ``lbf denoise``
    reads them; None: every statistic present). Returns PixelBuffers of ceil(H/f) x ceil(W/f) with a
    per-pixel ``spp`` map.
    """
    f = int(factor)
    if f < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    h, w = buffers.height, buffers.width
    hc, wc = -(-h // f), -(-w // f)
    wanted = None if keys is None else frozenset(keys)
    if wanted is not None and buffers.loaded is not None and not wanted <= buffers.loaded:
        raise ValueError(f"statistics {sorted(wanted - buffers.loaded)} are not loaded")

    def block_sum(a: np.ndarray) -> np.ndarray:  # (H, W, C) -> (hc, wc, C) sums over blocks, edge-padded
        if (hc * f, wc * f) != (h, w):
            a = np.pad(a, [(0, hc * f - h), (0, wc * f - w), (0, 0)], mode="edge")
        return _block_sums(np.ascontiguousarray(a, np.float32), f)

    n = np.asarray(buffers.pixel_spp, np.float32)[..., None]  # (H, W, 1)
    total = block_sum(n)
    inv_total, inv_total2 = 1.0 / total, 1.0 / total ** 2
    n2 = n * n
    arrays = {}
    for name, st in buffers.features.items():
        for stat in ch.STATS:
            key = ch.stat_key(name, stat)
            a = getattr(st, stat) if wanted is None or key in wanted else None
            if a is None:  # not wanted, or not loaded
                continue
            if stat == ch.VAR:
                arrays[key] = block_sum(n2 * a) * inv_total2
            else:  # mean and the two half means: weighted by the pixel counts (halves hold n/2 each)
                arrays[key] = block_sum(n * a) * inv_total
    loaded = buffers.loaded if wanted is None else frozenset(arrays)
    return buffers_from_arrays(arrays, 0, dict(buffers.attributes), spp_map=total[..., 0], loaded=loaded)


#: The coarsest estimate keeps at least this many pixels on the shorter side.
MIN_ESTIMATE_SIDE = 64
#: ... and merges at most this many pixels per side into one.
MAX_ESTIMATE_SCALE = 4


def auto_estimate_scale(height: int, width: int) -> int:
    """Block size for a cheap error estimate: the largest of 1, 2, 4 leaving >= 64 px on the short side."""
    s = 1
    while 2 * s <= MAX_ESTIMATE_SCALE and min(int(height), int(width)) // (2 * s) >= MIN_ESTIMATE_SIDE:
        s *= 2
    return s


def upsample_map(coarse: np.ndarray, factor: int, shape: tuple[int, int]) -> np.ndarray:
    """(hc, wc) map of factor x factor blocks -> (H, W) float32, bilinear between block centres.

    A full-resolution pixel (y, x) sits at coarse coordinate ((y + 0.5) / factor - 0.5, same for x);
    beyond the outermost centres the edge value is kept. Bilinear rather than repeating each block:
    block steps in the map moved samples across block edges (docs/benchmarks.md, issue 11).
    """
    from scipy.ndimage import map_coordinates

    f = int(factor)
    ys = (np.arange(int(shape[0])) + 0.5) / f - 0.5
    xs = (np.arange(int(shape[1])) + 0.5) / f - 0.5
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    return map_coordinates(np.asarray(coarse, np.float64), [yy, xx], order=1, mode="nearest").astype(np.float32)


def strategy_weights(strategy: str, buffers: PixelBuffers, method: Any = None, *, smooth_radius: int = 2,
                     threshold: float = DEFAULT_THRESHOLD,
                     clip_quantile: float | None = DEFAULT_CLIP_QUANTILE) -> np.ndarray:
    """(H, W) float64 weights >= 0 of ``strategy`` for the next samples.

    ``method`` is the instantiated denoiser for a method strategy: its ``error_estimate``, clipped
    at ``clip_quantile`` (``clip_error``; None: not clipped) and box-smoothed over ``smooth_radius``.
    """
    if strategy == UNIFORM:
        return np.ones((buffers.height, buffers.width))
    if strategy == THRESHOLD:
        return ThresholdSampler(threshold).weights(buffers)
    if method is None or not callable(getattr(method, "error_estimate", None)):
        raise UsageError(f"strategy {strategy!r} needs a method with error_estimate")
    return smooth_error(clip_error(method.error_estimate(buffers), clip_quantile), smooth_radius)


def _fill(weights: np.ndarray, total: int, caps: np.ndarray) -> np.ndarray:
    """Non-negative integers x <= caps, sum x == total, x ~ weights (water-filling + largest remainders)."""
    w = np.asarray(weights, np.float64).ravel().copy()
    caps = np.asarray(caps, np.int64).ravel()
    if total > int(caps.sum()):
        raise ValueError(f"cannot place {total} units in a capacity of {int(caps.sum())}")
    x = np.zeros_like(caps)
    w[caps <= 0] = 0.0
    remaining = int(total)
    active = caps > 0
    while remaining > 0:
        wa = np.where(active, w, 0.0)
        s = wa.sum()
        if s <= 0:  # no information left: spread evenly over pixels with room
            wa = active.astype(np.float64)
            s = wa.sum()
        ideal = wa / s * remaining
        room = caps - x
        full = active & (ideal >= room)
        if full.any():  # saturate, then re-spread what is left over the others
            remaining -= int(room[full].sum())
            x[full] = caps[full]
            active &= ~full
            continue
        base = np.floor(ideal).astype(np.int64)
        x += base
        remaining -= int(base.sum())
        if remaining > 0:
            frac = np.where(active & (x < caps), ideal - base, -1.0)
            order = np.argsort(-frac, kind="stable")[:remaining]
            x[order] += 1
            remaining = 0
    return x.reshape(np.shape(weights))


def allocate(weights: np.ndarray, counts: np.ndarray, new_samples: int, *, max_spp: int,
             rule: str = PROPORTIONAL) -> np.ndarray:
    """Even per-pixel sample counts to add, spending ``new_samples`` exactly.

    weights: (H, W) >= 0; counts: (H, W) current per-pixel counts (even); new_samples: even total
    to add; max_spp: per-pixel maximum of the final count. rule ``proportional``: the new samples
    proportional to ``weights``; ``sqrt``: the weights are expected errors at the current counts and
    the final counts minimise their expected sum (``optimal_targets``). Returns (H, W) int64, even,
    >= 0, summing to ``new_samples``. Raises ValueError when the maximum leaves too little room.
    """
    if new_samples < 0 or new_samples % 2:
        raise ValueError(f"new_samples must be even and >= 0, got {new_samples}")
    if rule not in ALLOCATIONS:
        raise ValueError(f"unknown allocation rule {rule!r}; choose one of {', '.join(ALLOCATIONS)}")
    counts = np.asarray(counts, np.int64)
    caps = np.maximum((int(max_spp) - counts) // 2, 0)
    w = np.maximum(np.nan_to_num(np.asarray(weights, np.float64), nan=0.0, posinf=0.0), 0.0)
    if rule == SQRT and new_samples > 0 and 2 * int(caps.sum()) >= new_samples:
        w = optimal_targets(w, counts, float(new_samples), counts + 2 * caps) - counts
    pairs = _fill(w, new_samples // 2, caps)
    return 2 * pairs


def optimal_targets(error: np.ndarray, counts: np.ndarray, new_samples: float, caps: np.ndarray) -> np.ndarray:
    """(H, W) float64 final counts N minimising sum_i e_i n_i / N_i with n <= N <= caps, sum(N - n) = new.

    ``error`` e_i is the expected error of pixel i at its current count n_i; a pixel's error falls as
    1 / count, so e_i n_i / N_i is its expected error after N_i samples. The minimum (Lagrange) is
    N_i = clip(c sqrt(e_i n_i), n_i, cap_i) with c found by bisection: the final count grows with the
    square root of the error, not linearly, and pixels whose target is below their count get nothing.
    """
    e = np.nan_to_num(np.maximum(np.asarray(error, np.float64), 0.0), nan=0.0, posinf=0.0)
    n = np.asarray(counts, np.float64)
    caps = np.maximum(np.asarray(caps, np.float64), n)
    s = np.sqrt(e * n)
    need = float(new_samples)
    if need <= 0.0:
        return n.copy()
    if need > float((caps - n).sum()):
        raise ValueError(f"cannot place {need} samples in a capacity of {float((caps - n).sum())}")
    if not (s > 0).any():
        return n + (caps - n) * (need / float((caps - n).sum()))

    def added(c: float) -> float:
        return float((np.clip(c * s, n, caps) - n).sum())

    lo, hi = 0.0, 1.0
    while added(hi) < need:
        hi *= 2.0
        if hi > 1e300:
            break
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if added(mid) < need:
            lo = mid
        else:
            hi = mid
    return np.clip(hi * s, n, caps)


def schedule(budget: int, initial_spp: int, iterations: int, npix: int) -> list[int]:
    """Total samples added per iteration after the initial pass: (budget - initial) * npix in even parts."""
    pairs = (int(budget) - int(initial_spp)) * int(npix) // 2
    base, extra = divmod(pairs, int(iterations))
    return [2 * (base + (1 if i < extra else 0)) for i in range(int(iterations))]


def check_adaptive_budget(budget: int, initial_spp: int, iterations: int, max_spp: int | None = None) -> None:
    """UsageError for an odd/too-small budget, initial >= budget, iterations < 1, or max below budget."""
    if budget < 4 or budget % 2:
        raise UsageError(f"--spp {budget}: an adaptive budget must be an even mean count >= 4")
    if initial_spp < 2 or initial_spp % 2:
        raise UsageError(f"--initial-spp {initial_spp}: must be an even count >= 2")
    if initial_spp >= budget:
        raise UsageError(f"--initial-spp {initial_spp} must be below the budget --spp {budget}")
    if iterations < 1:
        raise UsageError(f"--iterations {iterations}: must be >= 1")
    if max_spp is not None and max_spp < budget:
        raise UsageError(f"--max-spp {max_spp} must be >= the budget --spp {budget}")


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two equally-shaped arrays (average ranks for ties)."""
    from scipy.stats import spearmanr

    return float(spearmanr(np.ravel(a), np.ravel(b)).statistic)


def sample_map_rgb(spp_map: np.ndarray, max_spp: float | None = None) -> np.ndarray:
    """(H, W) per-pixel counts -> (H, W, 3) uint8 picture: dark blue (few) to yellow (max_spp)."""
    m = np.asarray(spp_map, np.float64)
    top = float(max_spp) if max_spp else float(max(m.max(), 1.0))
    t = np.clip(m / top, 0.0, 1.0)[..., None]
    low, mid, high = np.array([20, 20, 80.0]), np.array([200, 40, 90.0]), np.array([250, 230, 60.0])
    rgb = np.where(t < 0.5, low + (mid - low) * (t / 0.5), mid + (high - mid) * ((t - 0.5) / 0.5))
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
