"""The LBF denoiser for inference (no torch) and its fixed-parameter ablation.

Pipeline per tile: lbf.features.prepare_inputs -> theta -> lbf.filter.fast.apply_filter
-> lbf.features.spikes.remove_output_spikes. ``lbf`` gets theta per pixel from
the exported network (onnxruntime); ``cbf`` uses one hand-set theta for every
pixel: the same features, window and filter, without learning.

Large images are processed in tiles with a halo wide enough that the stitched
result equals the untiled one (lbf.inference.tiling).
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers
from lbf.inference.onnx_model import COLUMN_ALIGN, ModelError, ThetaModel
from lbf.inference.tiling import DEFAULT_TILE, run_tiled, run_tiled_bands

#: Where the trained default model is installed (package data).
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "default.onnx"
#: Padded tile origins are multiples of this: onnxruntime's theta is then bit-identical to the untiled
#: one (see onnx_model.COLUMN_ALIGN); preprocessing and filter are exact at any offset.
TILE_ALIGN = COLUMN_ALIGN
#: Output spike removal looks at the 8 neighbours of each filtered pixel.
SPIKE_HALO = 1


def default_model_path() -> Path:
    """The shipped model; ModelError when it is not installed."""
    if not DEFAULT_MODEL.is_file():
        raise ModelError(f"no default model installed at {DEFAULT_MODEL}; pass a model file "
                         "(lbf denoise --model model.onnx; make one with `lbf export RUN --out model.onnx`)")
    return DEFAULT_MODEL


def pipeline_halo(config: Any, feature_config: Any = None) -> int:
    """Pixels of context one output pixel depends on: preprocessing + filter window (+ NLM patch) + spike removal.

    ``feature_config``: the model's lbf.features.config.FeatureConfig (None: the defaults); the colour features
    widen the preprocessing's reach (lbf.features.preprocess_halo).

    For "nlm" also a band of lbf.filter.fast.BAND_H rows: its kernel's patch distances are running column sums
    started at the top row of a band, so the first band of a tile must lie in rows whose inputs equal the
    untiled ones for the bits to match (with r = 27 the rounded halo is 128 either way)."""
    from lbf.features import preprocess_halo
    from lbf.features.prefilter import PREFILTER_REACH

    if config.variant == "nlm":
        from lbf.filter.fast import BAND_H

        extra = config.nlm_patch_radius + BAND_H
    else:
        extra = 0
    if config.color_distance == "compressed_local":
        extra += 1  # the compared variance looks at the 8 neighbours (lbf.filter.config.local_level)
    elif config.color_distance == "compressed_prefiltered":
        extra += PREFILTER_REACH  # the compared colour is NL-means prefiltered (lbf.filter.config.prefiltered_guide)
    guard = int(getattr(config, "color_guard_radius", 0))
    extra += guard  # the guard looks this far for a brighter pixel
    if guard and getattr(config, "color_guard_source", "color") == "prefiltered":
        extra += PREFILTER_REACH  # ... in its NL-means prefiltered colour
    return int(preprocess_halo(feature_config)) + int(config.radius) + int(extra) + SPIKE_HALO


#: Up to this many pixels the kernels run on one thread: a small image's work is shorter than the cost of
#: waking and joining the thread pool per kernel call, which on a loaded machine dominates (bench_adaptive.py).
SINGLE_THREAD_PIXELS = 128 * 128


@contextmanager
def _single_thread_if_small(npix: int):
    """Run the enclosed numba kernels on one thread when ``npix`` <= SINGLE_THREAD_PIXELS."""
    if npix > SINGLE_THREAD_PIXELS:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def spikes_removed(image: np.ndarray, config: Any, features: np.ndarray | None = None) -> np.ndarray:
    """lbf.features.spikes.remove_output_spikes of a filtered (H, W, 3) image, or of each of a (K, H, W, 3)
    stack of them (lbf-select's candidates), with ``config``'s (the model's FilterConfig) test settings. With
    ``config.output_spike_space`` "demodulated" (and albedo demodulation) the test and the replacement run on
    the image divided by the albedo factor m of ``features`` (FilterInputs.features, (H, W, 13), required then;
    lbf.filter.demodulation.remodulation_factor, computed once for the stack), and the result is multiplied by m
    again."""
    from lbf.features.spikes import remove_output_spikes

    image = np.asarray(image)
    m = None
    if getattr(config, "output_spike_space", "output") == "demodulated" and config.albedo_demodulation:
        from lbf.filter.demodulation import remodulation_factor

        if features is None:
            raise ValueError("the output spike removal in the demodulated space needs the filter inputs' features")
        m = remodulation_factor(features)

    def removed(img: np.ndarray) -> np.ndarray:
        if m is not None:
            return remove_output_spikes(np.asarray(img, np.float32) / m, ddof=config.output_spike_ddof,
                                        min_neighbours=config.output_spike_min_neighbours) * m
        return remove_output_spikes(img, ddof=config.output_spike_ddof,
                                    min_neighbours=config.output_spike_min_neighbours)

    return removed(image) if image.ndim == 3 else np.stack([removed(img) for img in image])


def half_buffer_inputs(buffers: PixelBuffers, inputs: Any) -> tuple[Any, Any]:
    """``inputs`` (FilterInputs of ``buffers``) with the colour of each half buffer in turn: its mean (H, W, 3)
    float32 and twice the full mean's variance (a half holds half the samples); the features stay those of all
    samples."""
    color = buffers[ch.COLOR]
    half_var = np.ascontiguousarray(2.0 * inputs.color_var, np.float32)
    return tuple(replace(inputs, color=np.ascontiguousarray(h, np.float32), color_var=half_var)
                 for h in (color.half0, color.half1))


class _FilterDenoiser:
    """Shared tiled pipeline; subclasses provide ``config`` and ``theta_for(inputs)``."""

    needs_samples = False
    #: preprocessing uses every statistic of the colour and the five secondary-feature groups, not the
    #: screen positions (lbf.features.prepare_inputs); error_estimate also needs only these
    reads = tuple(ch.stat_key(f, s) for f in (ch.COLOR, *ch.SECONDARY_GROUPS) for s in ch.STATS)
    config: Any
    #: lbf.features.config.FeatureConfig of the preprocessing (None: the defaults)
    feature_config: Any = None
    tile: int
    progress: bool

    def theta_for(self, inputs: Any) -> np.ndarray:  # (H, W, K) float32
        raise NotImplementedError

    @property
    def halo(self) -> int:
        return pipeline_halo(self.config, self.feature_config)

    def denoise_untiled(self, buffers: PixelBuffers) -> np.ndarray:
        """The whole pipeline on ``buffers`` at once: (H, W, 3) float32."""
        from lbf.features import prepare_inputs
        from lbf.filter.fast import apply_filter

        inputs = prepare_inputs(buffers, self.feature_config)
        theta = self.theta_for(inputs)
        return np.asarray(spikes_removed(apply_filter(inputs, theta, self.config), self.config, inputs.features),
                          np.float32)

    def denoise(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W, 3) float32 denoised colour, tiled when the image exceeds ``tile``."""
        # tiles are views: prepare_inputs copies each statistic into its own planar stacks anyway
        return run_tiled(buffers, self.denoise_untiled, self.tile, self.halo, align=TILE_ALIGN,
                         progress=self.progress, desc=self.name, views=True)

    def denoise_rows(self, height: int, width: int, rows: Callable[[int, int], PixelBuffers]) -> np.ndarray:
        """Like denoise, for an image read a band of rows at a time: ``rows(y0, y1)`` -> PixelBuffers.

        Only the band the current row of tiles needs is in memory (lbf denoise on large files);
        the result equals ``denoise`` of the whole image.
        """
        return run_tiled_bands(height, width, rows, self.denoise_untiled, self.tile, self.halo, align=TILE_ALIGN,
                               progress=self.progress, desc=self.name)

    #: The error estimate runs on buffers this many times coarser (lbf.sampling.downsample_buffers);
    #: None: lbf.sampling.auto_estimate_scale of the image size (1 up to 127 px, 2 from 128, 4 from 256).
    estimate_scale: int | None = None

    def error_estimate(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W) float32 relative expected squared error of the output: the dual-buffer estimate.

        theta is predicted once from the full buffers (and raised by a colour guard from the full buffers'
        colour, lbf.filter.color_guard); each half buffer's colour (its own mean,
        variance 2x the full mean's) is filtered with that same theta, giving f0 and f1. The halves
        are independent, so E[(f0 - f1)^2] / 4 estimates the variance left in the filtered output.
        It does not see the filter's bias (a bias common to both halves cancels in f0 - f1);
        lbf.sampling smooths the map so a single noisy estimate does not starve its neighbours.
        Returned relative: mean over RGB of (f0 - f1)^2 / 4 / (out^2 + eps), out = (f0 + f1) / 2
        standing in for the full output (saves a third filter pass).

        With ``estimate_scale`` s > 1 (default: by image size, 2 from 128 px, 4 from 256 px) the
        whole estimate runs on the s x s block-merged buffers (exact merged statistics, each coarse
        pixel holding its block's samples) with the window radius divided by s (the same footprint
        in the image), and the coarse map is interpolated bilinearly back: about s^4 times cheaper in
        the filter, s^2 in the feature preparation and the network. The coarse filter uses pixel
        centres for its spatial term (spatial 'mean_position' is for the full-resolution output only: the
        merged buffers' screen positions are in fine pixels).
        """
        from lbf.sampling import auto_estimate_scale, downsample_buffers, upsample_map

        s = auto_estimate_scale(buffers.height, buffers.width) if self.estimate_scale is None \
            else int(self.estimate_scale)
        if s <= 1:
            return self._dual_buffer_estimate(buffers, self.config)
        coarse = downsample_buffers(buffers, s, self._estimate_reads(buffers))
        cfg = replace(self.config, radius=max(1, -(-int(self.config.radius) // s)), spatial="pixel")
        with _single_thread_if_small(coarse.height * coarse.width):
            est = self._dual_buffer_estimate(coarse, cfg)
        return upsample_map(est, s, (buffers.height, buffers.width))

    def _estimate_reads(self, buffers: PixelBuffers) -> tuple[str, ...]:
        """The statistics the coarse estimate uses: preprocessing's (``reads``) without the screen position,
        which the coarse filter's pixel-centre spatial term does not read; those ``buffers`` have loaded."""
        return tuple(k for k in _FilterDenoiser.reads if buffers.loaded is None or k in buffers.loaded)

    def _dual_buffer_estimate(self, buffers: PixelBuffers, config: Any) -> np.ndarray:
        """The dual-buffer estimate of ``error_estimate`` on ``buffers`` with filter ``config``."""
        from lbf.features import prepare_inputs
        from lbf.filter.color_guard import guard_color, guarded_theta
        from lbf.filter.fast import apply_filter
        from lbf.sampling import relative_error

        inputs = prepare_inputs(buffers, self.feature_config)
        # the colour guard from the full buffers' colour, once: both halves get the same θ (a mask from each
        # half's 2-spp colour would differ between them and its differences would count as variance)
        theta = guarded_theta(self.theta_for(inputs), guard_color(inputs, config), config)
        config = replace(config, color_guard_radius=0)
        halves = [np.asarray(spikes_removed(apply_filter(hin, theta, config), config, hin.features), np.float64)
                  for hin in half_buffer_inputs(buffers, inputs)]
        return relative_error((halves[0] - halves[1]) ** 2 / 4.0, (halves[0] + halves[1]) / 2.0)


class LBFDenoiser(_FilterDenoiser):
    """Learned bilateral filter: theta per pixel from the exported network."""

    name = "lbf"

    def __init__(self, *, model: str | os.PathLike | None = None, tile: int = DEFAULT_TILE, progress: bool = False,
                 threads: int | None = None, estimate_scale: int | None = None) -> None:
        if int(tile) < 0:
            raise ValueError(f"tile {tile} is negative")
        if estimate_scale is not None:
            if int(estimate_scale) < 1:
                raise ValueError(f"estimate_scale {estimate_scale} must be >= 1")
            self.estimate_scale = int(estimate_scale)
        path = default_model_path() if model is None else Path(model)
        self.model = ThetaModel(path, threads=threads)
        self.config = self.model.filter_config
        self.feature_config = self.model.feature_config  # the model's preprocessing (e.g. the "paper" preset)
        if self.config.spatial == "mean_position":  # the filter's spatial term reads the screen positions
            self.reads = type(self).reads + (ch.stat_key(ch.SCREEN, ch.MEAN),)
        self.tile, self.progress = int(tile), bool(progress)

    def theta_for(self, inputs: Any) -> np.ndarray:
        return self.model.predict(inputs.secondary)


@dataclass(frozen=True)
class SelectionInputs:
    """What 'lbf-select' blends, for one image: the K candidates and what the blend is decided from."""

    outputs: np.ndarray          # (K, H, W, 3) float32: the filter with θ times each scale, spikes removed
    errors: np.ndarray           # (K, H, W) float64: their per-pixel error estimates (lbf.filter.selection)
    inverse_weights: np.ndarray | None  # (K, H, W) float32 1/Σw of each ("sure" only)
    color_var: np.ndarray        # (H, W, 3) float32: the colour mean's variance
    spp: np.ndarray | float      # samples per pixel: the (H, W) map of an adaptive render, else a number


class SelectingLBFDenoiser(LBFDenoiser):
    """LBF whose θ is refined per pixel: the network's θ and scaled copies (lbf.filter.selection) are each
    filtered, in one pass of the filter (lbf.filter.fast.apply_filter_scales), and their outputs blended by an
    estimate of their error: SURE from that pass's weight sums (default), or the cross half-buffer estimate
    (two more passes, on each half buffer). The blend is the learned selector trained for the model
    (lbf.filter.selector; the file beside the model, ``NAME.selector.json``) when there is one and the estimate
    is SURE, else the soft minimum of the box-averaged estimates. ``selector``: None picks as just said (and
    the soft minimum when ``scales``, ``radius`` or ``tau``, its settings, are given), "softmin" always blends by
    the soft minimum, a path names a selector file (checked against the model; those settings must then be the
    ones it was trained with).
    ``error_estimate`` (adaptive sampling) is LBF's: the dual-buffer estimate of the network's own θ."""

    name = "lbf-select"

    def __init__(self, *, estimate: str | None = None, scales: tuple[float, ...] | None = None,
                 radius: int | None = None, tau: float | None = None, selector: str | os.PathLike | None = None,
                 **options: Any) -> None:
        from lbf.filter.fast import has_pair_kernel
        from lbf.filter.selection import SelectionConfig

        super().__init__(**options)
        given = {k: v for k, v in (("estimate", estimate), ("scales", scales), ("radius", radius), ("tau", tau))
                 if v is not None}
        self.selector = self._find_selector(selector, given)
        if self.selector is not None:
            learned = SelectionConfig(scales=self.selector.scales, radius=self.selector.soft_radius,
                                      tau=self.selector.tau)
            asked = SelectionConfig(**given)
            clash = [k for k in ("scales", "radius", "tau") if k in given and getattr(asked, k) != getattr(learned, k)]
            if clash:
                raise ModelError(f"lbf-select: {', '.join(f'{k}={getattr(asked, k)}' for k in clash)} given, but the "
                                 f"selector was trained with {', '.join(f'{k}={getattr(learned, k)}' for k in clash)}; "
                                 "leave them out or blend by the soft minimum (selector='softmin')")
            given.update(scales=learned.scales, radius=learned.radius, tau=learned.tau)
        self.selection = SelectionConfig(**given)
        if self.selection.estimate == "sure" and not has_pair_kernel(self.config):
            raise ModelError(f"lbf-select's 'sure' estimate needs the pair kernel's weight sums, which the model's "
                             f"filter ({self.config.variant!r}, spatial {self.config.spatial!r}) does not have; "
                             "use estimate='cross'")

    def _find_selector(self, selector: str | os.PathLike | None, given: dict) -> Any:
        """The lbf.filter.selector.Selector to blend with, or None for the soft minimum."""
        from lbf.filter.selector import SelectorError, load_selector, selector_path_for

        sure = given.get("estimate", "sure") == "sure"
        soft_minimum_asked = any(k in given for k in ("scales", "radius", "tau"))
        try:
            if selector is None:  # the model's own, unless the soft minimum's settings were given
                path = selector_path_for(self.model.path)
                use = sure and not soft_minimum_asked and path.is_file()
                return load_selector(path, self.model.path) if use else None
            if str(selector) == "softmin":
                return None
            if not sure:
                raise ModelError("lbf-select: a learned selector blends by the SURE estimate; it cannot be used "
                                 "with estimate='cross'")
            return load_selector(selector, self.model.path)
        except SelectorError as e:
            raise ModelError(str(e)) from None

    @property
    def halo(self) -> int:
        from lbf.filter.selector import DETAIL_RADIUS

        reach = self.selection.radius if self.selector is None else max(*self.selector.radii, DETAIL_RADIUS)
        return pipeline_halo(self.config, self.feature_config) + int(reach)

    def selection_inputs(self, buffers: PixelBuffers) -> SelectionInputs:
        """The candidates of ``buffers`` and their error estimates (what denoise_untiled blends)."""
        from lbf.features import prepare_inputs
        from lbf.filter.fast import apply_filter_scales
        from lbf.filter.selection import cross_half_error, sure_errors

        inputs = prepare_inputs(buffers, self.feature_config)
        theta = self.theta_for(inputs)
        config, sel = self.config, self.selection
        k = len(sel.scales)

        def candidates(filter_inputs: Any, inverse_weights: np.ndarray | None = None) -> np.ndarray:
            """(K, H, W, 3): every scale's image, each through the output spike removal."""
            return spikes_removed(apply_filter_scales(filter_inputs, theta, config, sel.scales,
                                                      inverse_weights=inverse_weights), config, filter_inputs.features)

        inverse_weights = None
        if k == 1:  # nothing to choose between: no estimate
            full = candidates(inputs)
            errors = np.zeros(full.shape[:3])
        elif sel.estimate == "sure":
            inverse_weights = np.empty((k,) + theta.shape[:2], np.float32)
            full = candidates(inputs, inverse_weights)
            errors = sure_errors(full, inputs.color, inputs.color_var, inverse_weights)
        else:
            full = candidates(inputs)
            half_a, half_b = half_buffer_inputs(buffers, inputs)
            out_a, out_b = candidates(half_a), candidates(half_b)
            errors = np.stack([cross_half_error(out_a[j], out_b[j], half_a.color, half_b.color, full[0])
                               for j in range(k)])
        spp = buffers.spp_map if buffers.spp_map is not None else float(buffers.spp)
        return SelectionInputs(full, errors, inverse_weights, inputs.color_var, spp)

    def denoise_untiled(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W, 3) float32: the scaled θ's filtered images blended by the selector or the soft minimum."""
        from lbf.filter.selection import blend_candidates
        from lbf.filter.selector import blend_with_selector

        s = self.selection_inputs(buffers)
        if self.selector is None:  # (one scale: blend_candidates returns it, so scale 1 is lbf's output bit for bit)
            return blend_candidates(s.outputs, s.errors, self.selection)
        return blend_with_selector(s.outputs, s.errors, s.inverse_weights, s.color_var, s.spp, self.selector)


@dataclass(frozen=True)
class CBFParams:
    """Fixed filter parameters of the ablation, one theta for every pixel.

    ``spatial`` multiplies the squared pixel distance (1/(2 sigma_s^2); 0.02 ~ sigma_s 5 px);
    the others multiply each feature group's variance-normalised squared distance.
    Defaults: hand-tuned from lbf.filter.config.TYPICAL_THETA with bench/tune_cbf.py on 8 procedural 96x96 scenes
    at 4 and 8 spp (datagen seed 77, not the test set): spatial x4 and every feature theta x2
    took mean relMSE from 0.0278 to 0.0227; the optimum is flat (0.0227-0.0231 over spatial
    0.02-0.04, features x1-x2).
    """

    spatial: float = 0.02
    world: float = 0.0
    normal: float = 0.02
    texture1: float = 0.18
    texture2: float = 1.6
    visibility: float = 2.6
    radius: int = 27
    tile: int = DEFAULT_TILE
    #: the colour term's distance, lbf.filter.config.COLOR_DISTANCES ("linear": the LBF paper's)
    color_distance: str = "linear"

    def __post_init__(self) -> None:
        for name in ch.THETA_NAMES:
            if not getattr(self, name) >= 0:
                raise ValueError(f"cbf: {name}={getattr(self, name)} must be >= 0")
        if self.radius < 1 or self.tile < 0:
            raise ValueError(f"cbf: radius {self.radius} must be >= 1 and tile {self.tile} >= 0")

    @property
    def theta(self) -> np.ndarray:
        """(6,) float32 in channels.THETA_NAMES order."""
        return np.array([getattr(self, n) for n in ch.THETA_NAMES], np.float32)


assert tuple(f.name for f in fields(CBFParams))[:len(ch.THETA_NAMES)] == ch.THETA_NAMES


class FixedThetaDenoiser(_FilterDenoiser):
    """Cross-bilateral filter with LBF's features and window and a fixed theta (the no-learning ablation)."""

    name = "cbf"

    def __init__(self, *, progress: bool = False, **options: Any) -> None:
        self.params = replace(CBFParams(), **options)  # TypeError names an unknown option
        from lbf.filter.config import FilterConfig

        self.config = FilterConfig(radius=self.params.radius, variant="bilateral",
                                   color_distance=self.params.color_distance)
        self.tile, self.progress = self.params.tile, bool(progress)

    def theta_for(self, inputs: Any) -> np.ndarray:
        return np.ascontiguousarray(np.broadcast_to(self.params.theta, (inputs.height, inputs.width,
                                                                         len(ch.THETA_NAMES))))
