"""Adaptive sampling loop: render, estimate the error, place the next samples, render again.

``ProgressiveRender`` keeps two per-pixel moment accumulators (the half buffers) of a
scene and adds samples to any pixel set with per-pixel counts: each call draws a
wavefront of exactly those pixel indices (half of each pixel's new samples into each
half buffer) and merges the moments with lbf.stats.PixelMoments' pairwise update.
Sampler seeds derive from (seed, iteration, half, time stratum, chunk), so no seed
repeats across iterations, and none equals a seed of render_buffers/render_reference.

``render_adaptive`` runs the loop: a uniform pass at ``initial_spp``, then
``iterations`` rounds that each spend an equal share of the remaining budget where
the strategy's weights (lbf.sampling) say; the final per-pixel counts average exactly
``budget``. The decisions live in lbf.sampling (pure numpy); this module only renders.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers, buffers_from_arrays
from lbf.datagen.renderer import (MAX_SAMPLES_PER_PASS, SetTime, _PassRunner, feature_arrays, pass_seed,
                                   renderer_name)
from lbf.stats import PixelMoments, half_buffer_stats

_NCH = len(ch.SAMPLE_CHANNELS)
# Seed-key prefixes: render_buffers uses 1 (passes), 7 (strata); render_reference 2 and 9.
_KEY_PASS = 3
_KEY_ROTATE = 8
_KEY_TIME = 10


class ProgressiveRender:
    """Noisy LBF buffers of one scene that can take more samples in any pixels.

    ``add(counts)`` traces counts[y, x] (even, >= 0) new samples per pixel; ``buffers()``
    returns the PixelBuffers so far (with the per-pixel ``spp`` map).
    """

    def __init__(self, scene, seed: int, *, max_depth: int = 8, set_time: SetTime | None = None,
                 time_strata: int = 1, total_spp: int = 8, sensor: int = 0) -> None:
        self.runner = _PassRunner(scene, max_depth, total_spp, sensor)
        self.seed = int(seed)
        self.max_depth = int(max_depth)
        self.set_time = set_time
        self.strata = max(1, int(time_strata)) if set_time is not None else 1
        npix = self.runner.npix
        self.acc = [PixelMoments(npix, _NCH), PixelMoments(npix, _NCH)]
        self.iteration = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.runner.height, self.runner.width

    @property
    def counts(self) -> np.ndarray:
        """(H, W) int64 samples per pixel so far."""
        return (self.acc[0].counts + self.acc[1].counts).reshape(self.shape)

    def add(self, counts: np.ndarray) -> None:
        """Trace counts[y, x] more samples in every pixel (even, >= 0): half into each half buffer."""
        counts = np.asarray(counts, np.int64).reshape(-1)
        if counts.shape[0] != self.runner.npix or (counts < 0).any() or (counts % 2).any():
            raise ValueError("counts must be an (H, W) array of even non-negative integers")
        half = counts // 2
        it = self.iteration
        strata = min(self.strata, max(1, int(half.max(initial=0))))  # at most one instant per sample pass
        for h in (0, 1):
            per_stratum = self._split_strata(half, it, h, strata)
            times = np.random.default_rng(pass_seed(self.seed, _KEY_TIME, it, h)).random(strata)
            for k, m in enumerate(per_stratum):
                pix = np.flatnonzero(m)
                if pix.size == 0:
                    continue
                t_k = (k + float(times[k])) / strata if self.set_time is not None else None
                if t_k is not None:
                    self.set_time(float(t_k))
                for c, sel in enumerate(_chunks(m[pix], MAX_SAMPLES_PER_PASS)):
                    mean_b, m2_b = self.runner.trace_pixels(pix[sel], m[pix[sel]],
                                                            pass_seed(self.seed, _KEY_PASS, it, h, k, c), True, t_k)
                    self.acc[h].add_at(pix[sel], m[pix[sel]], mean_b, m2_b)
        self.iteration += 1

    def _split_strata(self, half: np.ndarray, it: int, h: int, k: int) -> list[np.ndarray]:
        """Per-pixel counts of each of k time strata; the remainder samples go to a random rotation of strata."""
        if k == 1:
            return [half]
        rot = np.random.default_rng(pass_seed(self.seed, _KEY_ROTATE, it, h)).integers(0, k, half.shape[0])
        base, extra = np.divmod(half, k)
        return [base + (((j - rot) % k) < extra) for j in range(k)]

    def buffers(self, attributes: dict[str, Any] | None = None) -> PixelBuffers:
        """The PixelBuffers so far (every pixel needs >= 1 sample in each half)."""
        arrays = feature_arrays(half_buffer_stats(self.acc[0], self.acc[1]), *self.shape)
        attrs = {"seed": self.seed, "renderer": renderer_name(), "max_depth": self.max_depth,
                 "time_strata": self.strata, "iterations": self.iteration}
        attrs.update(attributes or {})
        return buffers_from_arrays(arrays, 0, attrs, spp_map=self.counts.astype(np.float32))


def _chunks(counts: np.ndarray, limit: int) -> list[slice]:
    """Consecutive slices of ``counts`` (>= 0) whose sums stay <= limit (a single larger pixel gets its own slice).

    Greedy from the start, as a loop adding one pixel at a time would cut; the cuts are found with one
    cumulative sum and a binary search per slice (a Python loop over every pixel cost ~15 ms per pass at 256 px).
    """
    c = np.asarray(counts, np.int64).reshape(-1)
    if c.size == 0:
        return [slice(0, 0)]
    cum = np.concatenate([[0], np.cumsum(c)])
    out, start = [], 0
    while start < c.size:
        # the furthest end with cum[end] - cum[start] <= limit, at least one pixel
        end = max(int(np.searchsorted(cum, cum[start] + int(limit), side="right")) - 1, start + 1)
        out.append(slice(start, end))
        start = end
    return out


@dataclass
class AdaptiveResult:
    """The final buffers, the per-iteration spp maps and timings (seconds)."""

    buffers: PixelBuffers
    maps: list[np.ndarray] = field(default_factory=list)
    render_seconds: float = 0.0
    estimate_seconds: float = 0.0


def render_adaptive(scene, budget: int, seed: int, *, strategy: str = "lbf", initial_spp: int = 4,
                    iterations: int = 1, max_spp: int | None = None, max_depth: int = 8,
                    set_time: SetTime | None = None, time_strata: int = 1, method: Any = None,
                    smooth_radius: int = 2, threshold: float | None = None,
                    clip_quantile: float | None | str = "default", allocation: str = "proportional",
                    progress: Callable[[str], None] | None = None, sensor: int = 0) -> AdaptiveResult:
    """Adaptively sampled buffers with a mean of exactly ``budget`` samples per pixel.

    strategy: see lbf.sampling (uniform, threshold, or a method with error_estimate; ``method``
    may pass an instance, else it is created with default options). max_spp: per-pixel cap
    (default 4 x budget). clip_quantile: where a method's error map is clipped (lbf.sampling.clip_error;
    "default": lbf.sampling.DEFAULT_CLIP_QUANTILE, None: not clipped). allocation: lbf.sampling.allocate's
    rule (``proportional`` or ``sqrt``) for a method's error map; uniform and threshold weights are not error
    estimates and always allocate proportionally. Raises lbf.errors.UsageError on a
    bad budget or strategy.
    """
    from lbf import sampling
    from lbf.methods import create_method

    max_spp = 4 * int(budget) if max_spp is None else int(max_spp)
    sampling.check_adaptive_budget(int(budget), int(initial_spp), int(iterations), max_spp)
    sampling.check_strategy(strategy)
    if method is None and strategy not in sampling.STRATEGIES:
        method = create_method(strategy)
    prog = ProgressiveRender(scene, seed, max_depth=max_depth, set_time=set_time, time_strata=time_strata,
                             total_spp=budget, sensor=sensor)
    h, w = prog.shape
    t_render = t_est = 0.0
    t0 = time.perf_counter()
    prog.add(np.full((h, w), int(initial_spp), np.int64))
    t_render += time.perf_counter() - t0
    maps = [prog.counts.copy()]
    for i, new in enumerate(sampling.schedule(budget, initial_spp, iterations, h * w)):
        t0 = time.perf_counter()
        current = prog.buffers()
        kw = {} if threshold is None else {"threshold": threshold}
        if clip_quantile != "default":
            kw["clip_quantile"] = clip_quantile
        weights = sampling.strategy_weights(strategy, current, method, smooth_radius=smooth_radius, **kw)
        add = sampling.allocate(weights, prog.counts, new, max_spp=max_spp,
                                rule=allocation if strategy not in sampling.STRATEGIES else sampling.PROPORTIONAL)
        t_est += time.perf_counter() - t0
        t0 = time.perf_counter()
        prog.add(add)
        t_render += time.perf_counter() - t0
        maps.append(prog.counts.copy())
        if progress is not None:
            progress(f"iteration {i + 1}/{iterations}: {int(add.sum())} samples to "
                     f"{int((add > 0).sum())} pixels (max {int(prog.counts.max())} spp)")
    bufs = prog.buffers({"adaptive": strategy, "initial_spp": int(initial_spp), "max_spp": max_spp})
    return AdaptiveResult(bufs, maps, t_render, t_est)


def write_sample_map(path: str, spp_map: np.ndarray, max_spp: float | None = None) -> None:
    """Write the per-pixel sample counts as a PNG (temporary file + rename)."""
    from PIL import Image

    from lbf.fsutil import atomic_path
    from lbf.sampling import sample_map_rgb

    with atomic_path(path, suffix=".png") as tmp:
        Image.fromarray(sample_map_rgb(spp_map, max_spp)).save(str(tmp), format="PNG")


def render_adaptive_cli(scene, cfg: Any, max_depth: int, progress: bool = False) -> AdaptiveResult:
    """The adaptive branch of ``lbf render``: cfg is a RenderConfig with ``adaptive`` set."""
    import sys

    say = (lambda msg: print(f"lbf render: {msg}", file=sys.stderr)) if progress else None
    return render_adaptive(scene, cfg.spp, cfg.seed, strategy=cfg.adaptive, initial_spp=cfg.initial_spp,
                           iterations=cfg.iterations, max_spp=cfg.max_spp, max_depth=max_depth, progress=say,
                           sensor=cfg.sensor,
                           clip_quantile="default" if cfg.clip_quantile is None else cfg.clip_quantile)


def datagen_initial_spp(level: int) -> int:
    """First-pass spp of an adaptive datagen level: half the level, rounded down to even, >= 2."""
    return max(2, (int(level) // 2) // 2 * 2)


def check_datagen_adaptive(strategy: str, levels: tuple[int, ...], record_spp: tuple[int, ...]) -> None:
    """UsageError (one line) when ``lbf datagen --adaptive`` cannot render these levels."""
    from lbf import sampling
    from lbf.errors import UsageError

    try:
        sampling.check_strategy(strategy)
        for level in levels:
            sampling.check_adaptive_budget(int(level), datagen_initial_spp(level), 1)
    except UsageError as exc:
        raise UsageError(str(exc).replace("--spp", "--spp level").replace("--initial-spp", "first pass")) from None
    if record_spp:
        raise UsageError("--samples-spp must be 0 with --adaptive (per-pixel counts differ)")


def render_datagen_level(scene, level: int, seed: int, strategy: str, *, max_depth: int,
                         set_time: SetTime | None, time_strata: int) -> PixelBuffers:
    """One adaptively sampled dataset level: mean ``level`` spp, half of it uniform first."""
    res = render_adaptive(scene, int(level), seed, strategy=strategy, initial_spp=datagen_initial_spp(level),
                          iterations=1, max_depth=max_depth, set_time=set_time, time_strata=time_strata)
    return res.buffers
