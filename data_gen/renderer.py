"""Render Mitsuba 3 scenes into lbf buffers (PixelBuffers) and references (Reference).

We draw the camera-sample wavefront ourselves (pixel index ``arange(P*N) // N``,
pixel offset, lens sample, as Mitsuba's own ``render`` does) and call the
integrator once per pass, so every sample's features and random numbers come
back individually. Reconstruction is a box filter: each sample counts only
for the pixel it was drawn in, so pixel noise stays independent.

Passes: half buffer 0 (the first spp/2 samples of each pixel) and half buffer 1
are separate passes with distinct seeds; each is split further into time
strata (motion blur) and into chunks of at most MAX_SAMPLES_PER_PASS samples
(memory). Within a pass, per-pixel sums of x and x^2 accumulate in float64
inside the render kernel (scatter-add); passes are merged with the pairwise
(Chan et al.) update of mean and centred sum of squares.

Needs a Mitsuba variant set by lbf.datagen.mitsuba_setup.init_mitsuba().
"""
from __future__ import annotations

import math
import warnings
from typing import Callable

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers, Reference, buffers_from_arrays, validate_spp
from lbf.stats import (REL_ERROR_EPSILON, PixelMoments, error_summary, half_buffer_stats, relative_std_error,
                       variance_of_mean)

#: Upper bound of samples traced in one integrator call.
MAX_SAMPLES_PER_PASS = 1 << 21  # bounds Dr.Jit's per-lane state (and the per-sample arrays with records)
DEFAULT_REF_PASS_SPP = 128  # per-pass overhead ~60 ms: bigger passes, fewer of them
#: Samples per pixel traced at one shutter instant in a reference of a moving scene: its time strata grow
#: with its spp (spp / 8 instants, capped by the scene's time_strata), so the time quadrature converges
#: with the sample count. Each instant is one pass (~36 ms of overhead at 128x128).
REF_SPP_PER_INSTANT = 8

SetTime = Callable[[float], None]

# Number of per-sample values the renderer extracts, in SAMPLE_CHANNELS order.
_NCH = len(ch.SAMPLE_CHANNELS)
# Slice of the primary features (screen .. visibility) inside SAMPLE_CHANNELS.
_NPRIMARY = sum(len(c) for c in ch.PRIMARY_FEATURES.values())
assert ch.SAMPLE_CHANNELS[:_NPRIMARY] == tuple(
    f"{f}.{c}" for f, comps in ch.PRIMARY_FEATURES.items() for c in comps)


def _mi():
    import mitsuba as mi

    if mi.variant() is None:
        raise RuntimeError("no Mitsuba variant set: call lbf.datagen.mitsuba_setup.init_mitsuba() first")
    from lbf.datagen import integrator  # noqa: F401  (registers "lbf_features")

    return mi


def renderer_name() -> str:
    """The ``renderer`` header attribute, e.g. ``'mitsuba 3.9.1 llvm_ad_rgb lbf_features'``."""
    mi = _mi()
    from lbf.datagen.integrator import INTEGRATOR_NAME

    return f"mitsuba {mi.__version__} {mi.variant()} {INTEGRATOR_NAME}"


def pass_seed(seed: int, *keys: int) -> int:
    """A 32-bit sampler seed for one pass, distinct for every (seed, keys) combination."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *[int(k) for k in keys]]).generate_state(1)[0])


def split_count(total: int, parts: int) -> list[int]:
    """``total`` split into ``parts`` near-equal non-negative integers (larger ones first)."""
    base, extra = divmod(int(total), int(parts))
    return [base + (1 if i < extra else 0) for i in range(parts)]


class _PassRunner:
    """Traces wavefronts of camera samples through LBFFeatureIntegrator for one scene."""

    def __init__(self, scene, max_depth: int, total_spp: int, sensor_index: int = 0):
        mi = _mi()
        if mi.is_spectral or mi.is_polarized:
            raise RuntimeError(f"Mitsuba variant {mi.variant()} is not supported; use an *_rgb variant")
        self.mi = mi
        self.scene = scene
        sensors = scene.sensors()
        if not sensors:
            raise ValueError("scene has no sensor")
        self.sensor = sensors[sensor_index]
        film = self.sensor.film()
        self.width, self.height = (int(v) for v in film.crop_size())
        self.offset = tuple(int(v) for v in film.crop_offset())
        self.integrator = mi.load_dict({"type": "lbf_features", "max_depth": int(max_depth)})
        base = self.sensor.sampler()
        # Samplers that round the sample count (stratified, ldsampler, orthogonal) cannot draw
        # an arbitrary number of samples per pass: use the independent sampler for those.
        kind = str(base).split("[", 1)[0]
        if kind in ("IndependentSampler", "MultijitterSampler"):
            self.base_sampler = base
        else:
            warnings.warn(f"scene sampler {kind} needs square sample counts; using the independent sampler",
                          RuntimeWarning, stacklevel=3)
            self.base_sampler = mi.load_dict({"type": "independent"})
        self.diff_scale = 1.0 / math.sqrt(max(1, total_spp))
        self._independent = None  # independent sampler of trace_pixels, made on first use

    @property
    def npix(self) -> int:
        return self.width * self.height

    def chunks(self, n: int) -> list[tuple[int, int, int, int]]:
        """Split a pass of n samples per pixel into (p0, p1, s0, s1) pixel-range x sample-range pieces."""
        per_pass = max(1, MAX_SAMPLES_PER_PASS)
        if self.npix * n <= per_pass:
            return [(0, self.npix, 0, n)]
        if self.npix <= per_pass:
            step = max(1, per_pass // self.npix)
            return [(0, self.npix, s, min(n, s + step)) for s in range(0, n, step)]
        rows = max(1, per_pass // self.width)  # one sample per pixel of a block of rows
        step_p = rows * self.width
        return [(p, min(self.npix, p + step_p), s, s + 1) for s in range(n) for p in range(0, self.npix, step_p)]

    def trace(self, p0: int, p1: int, n: int, seed: int, record_features: bool, time_value: float | None,
              keep_samples: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Trace n samples for each pixel of [p0, p1): (mean, m2, samples).

        ``mean`` and ``m2`` (centred sum of squares) are (p1-p0, C) float64 per-pixel moments of
        the pass, C = len(SAMPLE_CHANNELS) when ``record_features``, else 3 (colour only);
        ``samples`` is the (p1-p0, n, C) float32 per-sample data when ``keep_samples``, else None.
        ``time_value`` fills the time channel (None: the ray's own time).
        """
        mi = self.mi
        import drjit as dr

        count = (p1 - p0) * n
        sampler = self.base_sampler.clone()
        sampler.set_sample_count(n)
        sampler.set_samples_per_wavefront(n)
        sampler.seed(seed, count)

        # Opaque (not literal) pass constants: one compiled kernel serves every pass and chunk.
        block = dr.arange(mi.UInt32, count) // dr.opaque(mi.UInt32, n)
        idx = block + dr.opaque(mi.UInt32, p0)
        s1, s2, samples = self._trace_wavefront(sampler, idx, block, p1 - p0, count, record_features,
                                                time_value, keep_samples)
        return s1 / n, np.maximum(s2 - s1 * s1 / n, 0.0), samples

    def trace_pixels(self, pixels: np.ndarray, counts: np.ndarray, seed: int, record_features: bool,
                     time_value: float | None) -> tuple[np.ndarray, np.ndarray]:
        """Trace counts[i] >= 1 samples for pixel index pixels[i] (flat, row-major): (mean, m2), each (len(pixels), C).

        Per-pixel counts vary (adaptive sampling), so the independent sampler is used whatever the scene's.
        """
        mi = self.mi
        import drjit as dr

        counts = np.asarray(counts, np.int64)
        count, npx = int(counts.sum()), len(pixels)
        if self._independent is None:
            self._independent = mi.load_dict({"type": "independent"})
        # Dr.Jit bakes the wavefront size and the number of slots into the kernel: padded to a few
        # sizes, the kernel compiled for one round serves the next (else each round compiles anew,
        # seconds each). Padding samples go to a spare slot; lane i's random numbers do not depend on
        # the wavefront size, so the real samples are the same as without padding.
        size, slots = wavefront_bucket(count), wavefront_bucket(npx + 1)
        sampler = self._independent.clone()
        sampler.set_sample_count(1)
        sampler.set_samples_per_wavefront(1)
        sampler.seed(seed, size)
        block_np = np.repeat(np.arange(npx, dtype=np.uint32), counts)
        idx_np = np.asarray(pixels, np.uint32)[block_np]
        block = mi.UInt32(np.concatenate([block_np, np.full(size - count, npx, np.uint32)]))
        idx = mi.UInt32(np.concatenate([idx_np, np.full(size - count, idx_np[0] if count else 0, np.uint32)]))
        s1, s2, _ = self._trace_wavefront(sampler, idx, block, slots, size, record_features, time_value, False)
        n = counts[:, None].astype(np.float64)
        s1, s2 = s1[:npx], s2[:npx]
        return s1 / n, np.maximum(s2 - s1 * s1 / n, 0.0)

    def _trace_wavefront(self, sampler, idx, block, npx: int, count: int, record_features: bool,
                         time_value: float | None, keep_samples: bool):
        """Trace one wavefront: sample k is drawn in pixel idx[k] and summed into slot block[k] (< npx).

        Returns (per-slot sums of x, of x^2, each (npx, C) float64; per-sample (npx, n, C) float32 or None).
        """
        mi = self.mi
        import drjit as dr

        py = idx // self.width
        px = idx - py * self.width
        pos = mi.Vector2f(mi.Float(px + self.offset[0]), mi.Float(py + self.offset[1]))
        sample_pos = pos + sampler.next_2d()
        scale = mi.ScalarVector2f(1.0 / self.width, 1.0 / self.height)
        adjusted = (sample_pos - mi.ScalarVector2f(self.offset)) * scale
        aperture = mi.Point2f(0.5)
        if self.sensor.needs_aperture_sample():
            aperture = sampler.next_2d()
        time = mi.Float(self.sensor.shutter_open())
        if self.sensor.shutter_open_time() > 0:
            time += sampler.next_1d() * self.sensor.shutter_open_time()
        wavelength_sample = mi.Float(0.0)  # RGB variants only (checked in __init__)
        ray, ray_weight = self.sensor.sample_ray_differential(time, wavelength_sample, adjusted, aperture)
        ray.scale_differential(dr.opaque(mi.Float, self.diff_scale))

        f = self.integrator.trace(self.scene, sampler, ray, True, record_features)
        color = ray_weight * f.color
        if not record_features:
            out = [color.x, color.y, color.z]
        else:
            t = time if time_value is None else dr.opaque(mi.Float, float(time_value), count)
            out = [sample_pos.x, sample_pos.y, color.x, color.y, color.z,
                   f.world.x, f.world.y, f.world.z, f.normal.x, f.normal.y, f.normal.z,
                   f.texture1.x, f.texture1.y, f.texture1.z, f.texture2.x, f.texture2.y, f.texture2.z,
                   f.visibility, aperture.x, aperture.y, t, f.light.x, f.light.y]
            out = [o if dr.width(o) == count else dr.full(mi.Float, o[0], count) for o in out]
        # A rare NaN/Inf sample (degenerate geometry) becomes 0 rather than poisoning its pixel.
        out = [dr.select(dr.isfinite(o), o, 0.0) for o in out]
        # Per-pixel sums of x and x^2 accumulated in float64 inside the render kernel itself
        # (no per-sample arrays in memory); float64 keeps s2 - s1^2/n exact enough even for
        # world positions far from the origin.
        sums = []
        for o in out:
            x = mi.Float64(o)
            s1, s2 = dr.zeros(mi.Float64, npx), dr.zeros(mi.Float64, npx)
            dr.scatter_reduce(dr.ReduceOp.Add, s1, x, block)
            dr.scatter_reduce(dr.ReduceOp.Add, s2, x * x, block)
            sums += [s1, s2]
        dr.eval(*sums, *(out if keep_samples else ()))
        s = np.stack([np.asarray(v, dtype=np.float64) for v in sums]).reshape(len(out), 2, npx)
        samples = None
        if keep_samples:
            samples = np.stack([np.asarray(o, dtype=np.float32) for o in out], axis=1).reshape(npx, -1, len(out))
        return s[:, 0].T, s[:, 1].T, samples


def wavefront_bucket(n: int, limit: int = MAX_SAMPLES_PER_PASS) -> int:
    """The padded size of an n-lane adaptive wavefront: the first of 1024, 2048, 3072, ... (each step
    about x 2^(1/4), rounded up to a multiple of 1024) that is >= n, at most max(n, limit)."""
    b = 1024
    while b < n:
        b = max(b + 1024, math.ceil(b * 2 ** 0.25 / 1024) * 1024)
    return min(b, max(int(n), int(limit)))


def feature_arrays(stats: dict[str, np.ndarray], h: int, w: int) -> dict[str, np.ndarray]:
    """Per-pixel statistics (each (h*w, C_total), features in PRIMARY_FEATURES order) as the
    ``{feature}.{stat}`` -> (h, w, C) float32 arrays that buffers_from_arrays takes."""
    arrays: dict[str, np.ndarray] = {}
    # one contiguous cast per statistic, then contiguous copies of its column slices (a cast of each strided
    # slice took twice as long)
    as32 = {stat: np.asarray(arr, np.float32) for stat, arr in stats.items()}
    start = 0
    for feat, comps in ch.PRIMARY_FEATURES.items():
        sl = slice(start, start + len(comps))
        for stat, arr in as32.items():
            arrays[ch.stat_key(feat, stat)] = np.ascontiguousarray(arr[:, sl]).reshape(h, w, len(comps))
        start += len(comps)
    return arrays


def _strata_plan(n: int, strata: int, rng_seed: int, key: int) -> list[tuple[int, float | None]]:
    """(sample count, time) per stratum for n samples; jittered-stratified times in [0, 1)."""
    k_eff = max(1, min(int(strata), n))
    rng = np.random.default_rng(pass_seed(rng_seed, 7, key))
    jitter = rng.random(k_eff)
    return [(c, (k + float(jitter[k])) / k_eff) for k, c in enumerate(split_count(n, k_eff)) if c > 0]


def reference_strata(spp: int, time_strata: int, timed: bool) -> int:
    """Time strata of a ``spp`` reference: min(time_strata, ceil(spp / REF_SPP_PER_INSTANT)), 1 if static."""
    if not timed:
        return 1
    return max(1, min(int(time_strata), math.ceil(int(spp) / REF_SPP_PER_INSTANT)))


def _check_common(spp: int, time_strata: int, max_depth: int) -> None:
    if time_strata < 1:
        raise ValueError(f"time_strata must be >= 1, got {time_strata}")
    if max_depth < 1 and max_depth != -1:
        raise ValueError(f"max_depth must be >= 1 (or -1 for unbounded), got {max_depth}")


def render_buffers(scene, spp: int, seed: int, *, max_depth: int = 8, record_samples: bool = False,
                   set_time: SetTime | None = None, time_strata: int = 1, progress: bool = False,
                   sensor: int = 0) -> PixelBuffers:
    """Render noisy LBF buffers of a loaded ``mi.Scene`` at ``spp`` (even, >= 2) samples per pixel.

    Returns PixelBuffers (float32 HWC statistics of every primary feature) with
    attributes ``seed``, ``renderer``, ``max_depth``, ``time_strata``; with
    ``record_samples`` also SampleRecords (H, W, spp, len(SAMPLE_CHANNELS)),
    the first spp/2 samples of a pixel being half buffer 0. ``set_time(t)``
    moves the scene to time t in [0, 1): each half buffer is then rendered as
    min(time_strata, spp/2) passes at jittered-stratified times (the motion
    family's time_strata is unbounded in practice: one instant per 1-spp pass,
    spp instants in all). ``sensor``: index into ``scene.sensors()``.
    """
    spp = validate_spp(spp, "render_buffers")
    _check_common(spp, time_strata, max_depth)
    runner = _PassRunner(scene, max_depth, spp, sensor)
    h, w, npix = runner.height, runner.width, runner.npix
    half_n = spp // 2
    strata = time_strata if set_time is not None else 1
    acc = [PixelMoments(npix, _NCH), PixelMoments(npix, _NCH)]
    records = np.zeros((npix, spp, _NCH), np.float32) if record_samples else None

    jobs = []
    for half in (0, 1):
        slot = half * half_n
        for k, (n_k, t_k) in enumerate(_strata_plan(half_n, strata, seed, half)):
            for c, (p0, p1, s0, s1) in enumerate(runner.chunks(n_k)):
                jobs.append((half, k, c, t_k, p0, p1, s1 - s0, slot + s0))
            slot += n_k
    bar = _progress(progress, len(jobs), "render")
    try:
        current = None
        for half, k, c, t_k, p0, p1, n, slot in jobs:
            if set_time is not None and t_k != current:
                set_time(float(t_k))
                current = t_k
            mean_b, m2_b, x = runner.trace(p0, p1, n, pass_seed(seed, 1, half, k, c), True,
                                           t_k if set_time is not None else None, records is not None)
            acc[half].add(p0, p1, n, mean_b, m2_b)
            if records is not None:
                records[p0:p1, slot:slot + n] = x
            bar.update(1)
    finally:
        bar.close()

    arrays = feature_arrays(half_buffer_stats(acc[0], acc[1]), h, w)
    attrs = {"seed": int(seed), "renderer": renderer_name(), "max_depth": int(max_depth),
             "time_strata": int(min(strata, half_n))}
    samples = None if records is None else records.reshape(h, w, spp, _NCH)
    return buffers_from_arrays(arrays, spp, attrs, samples)


def reference_plan(spp: int, seed: int, *, pass_spp: int = DEFAULT_REF_PASS_SPP, time_strata: int = 1,
                   timed: bool = False) -> list[tuple[int, float | None]]:
    """(samples per pixel, time or None) of every pass of a ``spp`` reference, in merge order.

    The samples are split evenly over K = reference_strata(spp, time_strata)
    strata when ``timed`` (a scene with motion: min(time_strata, ceil(spp / 8))),
    each stratum into passes of at most ``pass_spp``; every pass of stratum k runs
    at its own jittered time (k + u)/K.
    """
    spp = int(spp)
    if spp < 1:
        raise ValueError(f"reference spp must be >= 1, got {spp}")
    if pass_spp < 1:
        raise ValueError(f"pass_spp must be >= 1, got {pass_spp}")
    strata = reference_strata(spp, time_strata, timed)
    plan: list[tuple[int, float | None]] = []
    rng = np.random.default_rng(pass_seed(seed, 9))
    for k, n_k in enumerate(split_count(spp, strata)):
        for n_p in split_count(n_k, math.ceil(n_k / pass_spp)):
            plan.append((n_p, (k + float(rng.random())) / strata if timed else None))
    return plan


#: One traced piece of a reference pass: (pass index, p0, p1, samples per pixel, mean (P, 3), M2 (P, 3)) float64.
PassChunk = tuple[int, int, int, int, np.ndarray, np.ndarray]


def _trace_reference(runner: "_PassRunner", plan: list[tuple[int, float | None]], passes, seed: int,
                     set_time: SetTime | None, bar) -> list[PassChunk]:
    out: list[PassChunk] = []
    current = None
    for p in passes:
        n_p, t_p = plan[p]
        for c, (p0, p1, s0, s1) in enumerate(runner.chunks(n_p)):
            if set_time is not None and t_p != current:
                set_time(float(t_p))
                current = t_p
            n = s1 - s0
            mean_b, m2_b, _ = runner.trace(p0, p1, n, pass_seed(seed, 2, p, c), False, None)
            out.append((p, p0, p1, n, mean_b, m2_b))
            bar.update(1)
    return out


def render_reference_passes(scene, spp: int, seed: int, passes, *, max_depth: int = 8,
                            pass_spp: int = DEFAULT_REF_PASS_SPP, set_time: SetTime | None = None,
                            time_strata: int = 1, sensor: int = 0) -> list[PassChunk]:
    """Trace only the passes ``passes`` (indices into reference_plan) of a reference; return their chunks.

    Merging the chunks of every pass in plan order with merge_reference gives
    exactly (bit for bit) what render_reference returns, wherever each pass ran.
    """
    _check_common(int(spp), time_strata, max_depth)
    plan = reference_plan(spp, seed, pass_spp=pass_spp, time_strata=time_strata, timed=set_time is not None)
    runner = _PassRunner(scene, max_depth, int(spp), sensor)
    return _trace_reference(runner, plan, passes, seed, set_time, _NoBar())


def merge_reference(width: int, height: int, spp: int, chunks: list[PassChunk],
                    attributes: dict) -> Reference:
    """The Reference (float32 HWC mean and variance of the mean) of all pass chunks, merged in list order.

    ``chunks`` must hold every pass of the plan, sorted by pass index (their
    order within a pass is the trace order); ValueError when a pixel got no
    sample or the counts do not add up to ``spp``.
    """
    npix = int(width) * int(height)
    acc = PixelMoments(npix, 3)
    for _p, p0, p1, n, mean_b, m2_b in chunks:
        if mean_b.shape != (p1 - p0, 3) or m2_b.shape != (p1 - p0, 3) or not 0 <= p0 < p1 <= npix:
            raise ValueError(f"reference chunk [{p0}, {p1}) has shape {mean_b.shape}, {m2_b.shape}")
        acc.add(p0, p1, n, mean_b, m2_b)
    if (acc.counts != int(spp)).any():
        raise ValueError(f"reference chunks give {int(acc.counts.min())}..{int(acc.counts.max())} samples per "
                         f"pixel, expected {int(spp)}")
    var = variance_of_mean(acc.counts, acc.m2)
    return Reference(acc.mean.reshape(height, width, 3).astype(np.float32),
                     var.reshape(height, width, 3).astype(np.float32), int(spp), dict(attributes))


def reference_attributes(seed: int, max_depth: int, strata: int, passes: int) -> dict:
    """Header attributes of a reference (the renderer needs a Mitsuba variant set)."""
    return {"seed": int(seed), "renderer": renderer_name(), "max_depth": int(max_depth),
            "time_strata": int(strata), "passes": int(passes)}


def render_reference(scene, spp: int, seed: int, *, max_depth: int = 8, pass_spp: int = DEFAULT_REF_PASS_SPP,
                     set_time: SetTime | None = None, time_strata: int = 1, progress: bool = True,
                     sensor: int = 0) -> Reference:
    """Render a high-spp colour reference of a loaded ``mi.Scene``.

    ``spp`` samples per pixel are traced in passes of at most ``pass_spp`` with
    distinct seeds, accumulated in float64 (see reference_plan for the passes
    and their times under motion). Returns Reference with colour mean and
    per-pixel variance of the mean (float32 HWC) and attributes ``seed``,
    ``renderer``, ``max_depth``, ``time_strata``, ``passes``. ``sensor``: index
    into ``scene.sensors()``.
    """
    spp = int(spp)
    plan = reference_plan(spp, seed, pass_spp=pass_spp, time_strata=time_strata, timed=set_time is not None)
    _check_common(spp, time_strata, max_depth)
    runner = _PassRunner(scene, max_depth, spp, sensor)
    n_jobs = sum(len(runner.chunks(n_p)) for n_p, _ in plan)
    bar = _progress(progress, n_jobs, "reference")
    try:
        chunks = _trace_reference(runner, plan, range(len(plan)), seed, set_time, bar)
    finally:
        bar.close()
    strata = reference_strata(spp, time_strata, set_time is not None)
    return merge_reference(runner.width, runner.height, spp, chunks,
                           reference_attributes(seed, max_depth, strata, len(plan)))


# ----------------------------------------------------------------- references rendered to an error target

#: Safety margin on the 1/sqrt(spp) prediction of the next round's sample count.
ROUND_MARGIN = 1.1
#: Bounds on how much one round may multiply the total sample count (the prediction is only an estimate).
ROUND_GROWTH = (1.25, 4.0)


def next_reference_spp(total: int, error: float, target: float, max_spp: int,
                       pass_spp: int = DEFAULT_REF_PASS_SPP) -> int:
    """Total samples per pixel after the next round; ``total`` itself means stop.

    Stops when ``error`` (mean per-pixel relative standard error after ``total``
    spp) is at most ``target``, or ``total`` reached ``max_spp``. Otherwise predicts
    the count that reaches the target from error ~ 1/sqrt(spp), times ROUND_MARGIN,
    keeps it within ROUND_GROWTH x total, rounds it up to whole ``pass_spp`` passes
    (multiples of ``total`` while that is smaller) and caps it at ``max_spp``.
    """
    total, max_spp = int(total), int(max_spp)
    if not error > target or total >= max_spp:  # (a NaN error also stops)
        return total
    want = total * (error / target) ** 2 * ROUND_MARGIN
    want = min(max(want, ROUND_GROWTH[0] * total), ROUND_GROWTH[1] * total)
    step = max(1, min(int(pass_spp), total))  # whole passes (small totals: multiples of the total so far)
    want = int(math.ceil(want / step)) * step
    return min(max(want, total + 1), max_spp)


def round_seed(seed: int, round_index: int) -> int:
    """Base seed of round ``round_index`` of a converged reference (round 0: ``seed`` itself, so a reference
    that meets its target in the first round is the plain ``render_reference`` at that spp, bit for bit)."""
    return int(seed) if round_index == 0 else pass_seed(seed, 11, round_index)


def render_reference_converged(scene, start_spp: int, seed: int, target: float, max_spp: int, *,
                               eps: float = REL_ERROR_EPSILON, max_depth: int = 8,
                               pass_spp: int = DEFAULT_REF_PASS_SPP, set_time: SetTime | None = None,
                               time_strata: int = 1, sensor: int = 0) -> Reference:
    """A reference rendered in rounds until its mean per-pixel relative standard error is <= ``target``.

    Round 0 traces ``start_spp`` samples per pixel; after each round the per-pixel
    relative standard error of the mean (lbf.stats.relative_std_error with ``eps``,
    from the reference's own variance of the mean) is averaged over pixels, and
    next_reference_spp picks the next total, up to ``max_spp``. Each round is a
    reference_plan of its own with its own base seed (round_seed), so no pass seed
    repeats; every chunk merges into one float64 accumulator exactly as
    merge_reference does. Returns the Reference with the usual attributes plus
    ``ref_target_error``, ``ref_error_epsilon``, ``ref_rounds``, ``ref_rel_error_mean``,
    ``ref_rel_error_p95``, ``ref_rel_error_max`` and ``ref_round_spp`` (totals after each round, text).
    """
    start_spp, max_spp = int(start_spp), int(max_spp)
    if start_spp < 2 or max_spp < start_spp:
        raise ValueError(f"need 2 <= start_spp <= max_spp, got {start_spp} and {max_spp}")
    if not target > 0:
        raise ValueError(f"target error must be > 0, got {target}")
    _check_common(start_spp, time_strata, max_depth)
    runner = _PassRunner(scene, max_depth, start_spp, sensor)
    h, w, npix = runner.height, runner.width, runner.npix
    acc = PixelMoments(npix, 3)
    timed = set_time is not None
    total, n_pass, rounds, totals, n_round = 0, 0, 0, [], start_spp
    strata = 0
    while True:
        rs = round_seed(seed, rounds)
        plan = reference_plan(n_round, rs, pass_spp=pass_spp, time_strata=time_strata, timed=timed)
        for _p, p0, p1, n, mean_b, m2_b in _trace_reference(runner, plan, range(len(plan)), rs, set_time, _NoBar()):
            acc.add(p0, p1, n, mean_b, m2_b)
        strata = strata + reference_strata(n_round, time_strata, timed) if timed else 1  # instants, all rounds
        total += n_round
        n_pass += len(plan)
        rounds += 1
        totals.append(total)
        var = variance_of_mean(acc.counts, acc.m2).reshape(h, w, 3)
        summary = error_summary(relative_std_error(acc.mean.reshape(h, w, 3), var, eps))
        nxt = next_reference_spp(total, summary["mean"], target, max_spp, pass_spp)
        if nxt <= total:
            break
        n_round = nxt - total
    attrs = reference_attributes(seed, max_depth, strata, n_pass)
    attrs.update(ref_target_error=float(target), ref_error_epsilon=float(eps), ref_rounds=rounds,
                 ref_rel_error_mean=summary["mean"], ref_rel_error_p95=summary["p95"],
                 ref_rel_error_max=summary["max"], ref_round_spp=" ".join(map(str, totals)))
    return Reference(acc.mean.reshape(h, w, 3).astype(np.float32), var.astype(np.float32), total, attrs)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(enabled: bool, total: int, desc: str):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="pass", leave=False)


__all__ = ["render_buffers", "render_reference", "renderer_name", "pass_seed", "split_count",
           "reference_plan", "render_reference_passes", "merge_reference", "reference_attributes",
           "MAX_SAMPLES_PER_PASS", "render_reference_converged", "next_reference_spp", "round_seed"]
