"""Parameters of the LBF cross-bilateral filter (shared by the torch and the numba implementation)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

from lbf import channels as ch

#: Filter variants: "bilateral" (per-pixel colour distance times the constant λ), "nlm"
#: (NL-means patch distance on colour times a 7th learned parameter) and "bilateral_color" (the
#: bilateral colour distance times λ·θ_colour, θ_colour a 7th learned per-pixel parameter).
VARIANTS: Final[tuple[str, ...]] = ("bilateral", "nlm", "bilateral_color")
#: Variants with a 7th per-pixel parameter, and its name.
EXTRA_THETA: Final[dict[str, str]] = {"nlm": ch.THETA_NLM_COLOR, "bilateral_color": ch.THETA_COLOR_WEIGHT}

#: How the bilateral colour term compares two colours: "linear" (the LBF paper: the difference of the
#: colour means over the sum of their variances) or "compressed" (the same on c/(1+c), each variance mapped by
#: the derivative squared, 1/(1+c)^4: a bright, very noisy neighbour no longer looks close to a dim centre) or
#: "compressed_local" (the same u, the derivative taken at the pixel's colour capped at its brightest 8-neighbour:
#: a lone firefly keeps a large variance and is averaged away, a highlight of two or more pixels stays apart) or
#: "compressed_prefiltered" (the same u and variance, NL-means prefiltered like the features: the term compares
#: a less noisy guide colour, as the cross filters of RDFC and NFOR do; the filter still averages the noisy colour).
COLOR_DISTANCES: Final[tuple[str, ...]] = ("linear", "compressed", "compressed_local", "compressed_prefiltered")
#: Where the post-filter spike test runs (FilterConfig.output_spike_space)
OUTPUT_SPIKE_SPACES: Final[tuple[str, ...]] = ("output", "demodulated")

#: A neighbour whose exponent is >= this gets weight 0 in both implementations (FilterConfig.exponent_cutoff's
#: default). The centre pixel always has exponent 0 (weight 1), so skipping changes an output by at most
#: (2r+1)² · exp(-30) ≈ 2.8e-10 (r=27) of the largest colour difference in the window: exact in float32.
EXPONENT_CUTOFF: Final[float] = 30.0
#: The largest exponent cutoff the float32 kernels support: exp(−87) ≈ 1.6e-38 is the last weight in
#: float32's normal range (their fast exp builds 2^n from exponent bits). The "paper" preset's "no cutoff".
MAX_EXPONENT_CUTOFF: Final[float] = 87.0
#: Spatial distance of the filter: "pixel" (‖Δ pixel index‖², pixel centres) or "mean_position"
#: (‖p̄_i − p̄_j‖², p̄ the per-pixel mean raster position of the samples: the LBF authors' code).
SPATIAL_MODES: Final[tuple[str, ...]] = ("pixel", "mean_position")
#: What the colour guard's mask compares (FilterConfig.color_guard_source; lbf.filter.color_guard.guard_color).
GUARD_SOURCES: Final[tuple[str, ...]] = ("color", "prefiltered")

#: Added to the colour variance sum in the colour distance (avoids 0/0 on noise-free pixels).
COLOR_VAR_EPS: Final[float] = 1e-10

#: Typical filter parameters, by theta name: the values the LBF paper's trained network gives at
#: average inputs (world position ~ 0), plus ours for the NL-means colour term. The untrained net
#: starts there (lbf.model) and the fixed-theta ablation was tuned from there (lbf.inference.method).
TYPICAL_THETA: Final[dict[str, float]] = {
    "spatial": 0.005, ch.WORLD: 0.0, ch.NORMAL: 0.01, ch.TEXTURE1: 0.09, ch.TEXTURE2: 0.8,
    ch.VISIBILITY: 1.3, ch.THETA_NLM_COLOR: 0.5, ch.THETA_COLOR_WEIGHT: 1.0,
    ch.THETA_NOISY_BLEND: 5.0,  # α = 1 − e^−5 ≈ 0.993: an untrained net starts at (almost) the plain filter
}


@dataclass(frozen=True)
class FilterConfig:
    """The LBF filter: window radius, variant and the fixed constants of the LBF paper."""

    radius: int = field(default=27, metadata={"help": "window radius r: (2r+1)^2 neighbours (LBF: 27 = 55x55)"})
    variant: str = field(default="bilateral", metadata={
        "help": "colour term: 'bilateral' (per-pixel distance x lambda), 'nlm' (NL-means patch distance x "
                "a 7th learned theta) or 'bilateral_color' (per-pixel distance x lambda x a 7th learned theta)",
        "choices": VARIANTS})
    color_coefficient: float = field(default=1.0 / 98.0, metadata={
        "help": "lambda of the bilateral colour term, 1/(2*7^2) in LBF (unused by 'nlm')"})
    nlm_patch_radius: int = field(default=3, metadata={"help": "patch radius of the 'nlm' colour distance (3 = 7x7)"})
    feature_var_floor: float = field(default=1e-4, metadata={
        "help": "feature distances divide by max(floor, centre pixel's prefiltered variance)"})
    color_distance: str = field(default="linear", metadata={
        "help": "bilateral colour term on the 'linear' colour (LBF) or 'compressed' c/(1+c) with the variance "
                "mapped by the derivative (keeps bright, noisy highlights out of dim neighbours; not for 'nlm'); "
                "'compressed_local': the derivative at the colour capped at its brightest 8-neighbour (a lone "
                "firefly is not kept apart)",
        "choices": COLOR_DISTANCES})
    spatial: str = field(default="pixel", metadata={
        "help": "spatial term: 'pixel' (squared distance of the pixel centres) or 'mean_position' (of the pixels' "
                "mean sample raster positions, the screen feature; LBF authors' code)", "choices": SPATIAL_MODES})
    exponent_cutoff: float = field(default=EXPONENT_CUTOFF, metadata={
        "help": f"neighbours whose exponent is >= this get weight 0 (at most {MAX_EXPONENT_CUTOFF:g}: the end of "
                f"float32's normal range, i.e. no cutoff)"})
    albedo_demodulation: bool = field(default=False, metadata={
        "help": "average the colour divided by the pixel's (prefiltered, floored) first-hit texture and multiply "
                "the output by it again: the filter then smooths what multiplies the albedo and keeps texture "
                "detail (lbf.filter.demodulation; not in the LBF paper)"})
    color_guard_radius: int = field(default=0, metadata={
        "help": "'bilateral_color': raise the learned colour weight to >= 1 at pixels with a much brighter pixel "
                "within this radius (lbf.filter.color_guard; keeps small highlights apart); 0: off"})
    color_guard_threshold: float = field(default=0.4, metadata={
        "help": "the colour guard's contrast: the window's maximum of the compressed level c/(1+c) minus the "
                "pixel's, in (0, 1)"})
    color_guard_source: str = field(default="color", metadata={
        "help": "the colour the guard's mask compares: 'color' (the pixels' colour) or 'prefiltered' (its NL-means "
                "prefilter, so that noise alone does not look like a brighter pixel)", "choices": GUARD_SOURCES})
    color_guard_floor: float = field(default=1.0, metadata={
        "help": "the learned colour weight is raised to at least this at guarded pixels (> 0; 1: the plain "
                "filter's lambda)"})
    noisy_blend: bool = field(default=False, metadata={
        "help": "one more learned per-pixel parameter β (the last): the output is α·filtered + (1 − α)·the "
                "pixel's noisy colour with α = 1 − exp(−β), before the post-filter spike removal "
                "(lbf.filter.blend; not in the LBF paper)"})
    output_spike_ddof: int = field(default=0, metadata={
        "help": "post-filter spike test: standard deviation of the neighbours with 1/(n - ddof) (0: population, "
                "1: sample std as in the LBF authors' code)"})
    output_spike_min_neighbours: int = field(default=5, metadata={
        "help": "post-filter spike test: pixels with fewer in-image neighbours are not tested (5: image corners "
                "are skipped; 3: every pixel, as in the LBF authors' code)"})
    output_spike_space: str = field(default="output", metadata={
        "help": "what the post-filter spike removal tests and replaces: the output, or with albedo demodulation "
                "the demodulated output (output / albedo factor, multiplied back after), so texture finer than a "
                "pixel is not taken for fireflies (docs/filter.md; not in the LBF paper)",
        "choices": OUTPUT_SPIKE_SPACES})

    def __post_init__(self) -> None:
        if not isinstance(self.radius, int) or self.radius < 0:
            raise ValueError(f"radius must be an integer >= 0, got {self.radius!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {self.variant!r}")
        if not isinstance(self.nlm_patch_radius, int) or self.nlm_patch_radius < 0:
            raise ValueError(f"nlm_patch_radius must be an integer >= 0, got {self.nlm_patch_radius!r}")
        if not self.feature_var_floor > 0:
            raise ValueError(f"feature_var_floor must be > 0, got {self.feature_var_floor!r}")
        if self.color_distance not in COLOR_DISTANCES:
            raise ValueError(f"color_distance must be one of {', '.join(COLOR_DISTANCES)}, got {self.color_distance!r}")
        if self.color_distance != "linear" and self.variant == "nlm":
            raise ValueError("color_distance applies to the bilateral colour term; the 'nlm' variant needs 'linear'")
        if not self.color_coefficient >= 0:
            raise ValueError(f"color_coefficient must be >= 0, got {self.color_coefficient!r}")
        if self.spatial not in SPATIAL_MODES:
            raise ValueError(f"spatial must be one of {', '.join(SPATIAL_MODES)}, got {self.spatial!r}")
        if self.spatial == "mean_position" and self.variant == "nlm":
            raise ValueError("spatial 'mean_position' is implemented for the bilateral variants, not 'nlm'")
        if self.spatial == "mean_position" and self.color_distance != "linear":
            raise ValueError("spatial 'mean_position' (the LBF authors' term) is implemented with the 'linear' "
                             "colour distance only")
        if self.variant == "nlm" and self.exponent_cutoff != EXPONENT_CUTOFF:
            raise ValueError(f"exponent_cutoff other than {EXPONENT_CUTOFF:g} is implemented for the bilateral "
                             f"variants, not 'nlm'")
        if not 0 < self.exponent_cutoff <= MAX_EXPONENT_CUTOFF:
            raise ValueError(f"exponent_cutoff must be in (0, {MAX_EXPONENT_CUTOFF:g}], got {self.exponent_cutoff!r}")
        if not isinstance(self.albedo_demodulation, bool):
            raise ValueError(f"albedo_demodulation must be true or false, got {self.albedo_demodulation!r}")
        if not isinstance(self.color_guard_radius, int) or self.color_guard_radius < 0:
            raise ValueError(f"color_guard_radius must be an integer >= 0, got {self.color_guard_radius!r}")
        if self.color_guard_radius > 0 and self.variant != "bilateral_color":
            raise ValueError("color_guard_radius raises the learned colour weight of the 'bilateral_color' variant; "
                             f"the {self.variant!r} variant has none")
        if not isinstance(self.noisy_blend, bool):
            raise ValueError(f"noisy_blend must be true or false, got {self.noisy_blend!r}")
        if not 0 < self.color_guard_threshold < 1:
            raise ValueError(f"color_guard_threshold must be in (0, 1), got {self.color_guard_threshold!r}")
        if self.color_guard_source not in GUARD_SOURCES:
            raise ValueError(f"color_guard_source must be one of {', '.join(GUARD_SOURCES)}, "
                             f"got {self.color_guard_source!r}")
        if not (isinstance(self.color_guard_floor, (int, float)) and 0 < self.color_guard_floor < float("inf")):
            raise ValueError(f"color_guard_floor must be a finite number > 0, got {self.color_guard_floor!r}")
        if self.output_spike_space not in OUTPUT_SPIKE_SPACES:
            raise ValueError(f"output_spike_space must be one of {', '.join(OUTPUT_SPIKE_SPACES)}, "
                             f"got {self.output_spike_space!r}")
        if self.output_spike_ddof not in (0, 1):
            raise ValueError(f"output_spike_ddof must be 0 or 1, got {self.output_spike_ddof!r}")
        if not isinstance(self.output_spike_min_neighbours, int) or not 2 <= self.output_spike_min_neighbours <= 8:
            raise ValueError(f"output_spike_min_neighbours must be an integer in [2, 8], "
                             f"got {self.output_spike_min_neighbours!r}")

    @property
    def num_theta(self) -> int:
        """Number of per-pixel parameters: 6 (channels.THETA_NAMES), 7 with the 'nlm' or 'bilateral_color' one,
        one more with noisy_blend."""
        return len(self.theta_names)

    @property
    def theta_names(self) -> tuple[str, ...]:
        """Names of the parameters in theta order."""
        extra = EXTRA_THETA.get(self.variant)
        return (ch.THETA_NAMES + ((extra,) if extra else ())
                + ((ch.THETA_NOISY_BLEND,) if self.noisy_blend else ()))

    @property
    def window(self) -> int:
        """Window side 2r+1."""
        return 2 * self.radius + 1


def distance_color(color: np.ndarray, color_var: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """The colour and variance the bilateral colour term compares, from planar (3, H, W) or HWC float arrays
    ("compressed_local": planar only, it looks at each pixel's 8 neighbours; "compressed_prefiltered": planar only).

    "linear": the inputs themselves (no copy). "compressed": u = c/(1+c) and var·(1+c)^-4 (the variance of u
    to first order), with c clamped at 0; same shape and dtype as the inputs. Values in [0, 1) for u.
    "compressed_local": the same u and var·(1+m)^-4 with m = local_level(c): the derivative of the compression
    taken at a colour no pixel can raise on its own (docs/filter.md). "compressed_prefiltered" (planar only): the
    compressed u and its variance through the features' NL-means prefilter (lbf.features.prefilter, one group of
    three channels), which reads lbf.features.prefilter.PREFILTER_REACH pixels around each pixel.
    """
    if mode == "linear":
        return color, color_var
    if mode not in COLOR_DISTANCES:
        raise ValueError(f"color_distance must be one of {', '.join(COLOR_DISTANCES)}, got {mode!r}")
    dt = np.result_type(color.dtype, np.float32)
    c = np.maximum(color, 0).astype(dt, copy=False)
    g = (1 / (1 + c)).astype(dt, copy=False)  # du/dc = g^2
    u = c * g  # c/(1+c), accurate also for small c (1 - g is not)
    if mode == "compressed_local":
        g = (1 / (1 + local_level(c))).astype(dt, copy=False)
    g2 = g * g
    uvar = (color_var * (g2 * g2)).astype(dt, copy=False)
    if mode == "compressed_prefiltered":
        return prefiltered_guide(u, uvar)
    return u, uvar


#: The guide's consistency scale k: a pixel takes the prefiltered colour with weight exp(−Δ²/(k·V)), Δ² the mean
#: squared change the prefilter made, V the mean variance of u (both over RGB). Where the prefilter changed
#: more than the noise explains (a small highlight smoothed into its surroundings) the pixel keeps its own
#: u. k = 4 was picked with the shipped network's θ on the two validation splits (docs/benchmarks.md).
GUIDE_CONSISTENCY: Final[float] = 4.0


def prefiltered_guide(u: np.ndarray, uvar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The "compressed_prefiltered" guide from planar (3, H, W) u and its variance: their NL-means prefiltered
    values (lbf.features.prefilter.nlm_prefilter_planar as one group, in float32) mixed with u and its variance
    per pixel by the weight w = exp(−mean_c (ũ − u)² / (GUIDE_CONSISTENCY · mean_c V_u)): (u + w(ũ − u),
    V_u + w(Ṽ − V_u)), in the inputs' dtype."""
    from lbf.features.prefilter import nlm_prefilter_planar

    if u.ndim != 3 or u.shape[0] != 3:
        raise ValueError(f"compressed_prefiltered needs planar (3, H, W) colour, got shape {u.shape}")
    gu, gv = nlm_prefilter_planar(u, uvar, np.array([0, 3], np.int64))
    u32, v32 = np.asarray(u, np.float32), np.asarray(uvar, np.float32)
    change = ((gu - u32) ** 2).mean(axis=0)
    w = np.exp(-change / (np.float32(GUIDE_CONSISTENCY) * v32.mean(axis=0) + np.float32(1e-12)))
    guide = u32 + w * (gu - u32)
    gvar = v32 + w * (gv - v32)
    return guide.astype(u.dtype, copy=False), gvar.astype(u.dtype, copy=False)


def local_level(c: np.ndarray) -> np.ndarray:
    """min(c_i, max of c over the 8 neighbours of i) per channel, for planar (C, H, W) c >= 0; neighbours
    outside the image count as 0. A pixel brighter than all its neighbours (a firefly) gets its brightest
    neighbour's level; any other pixel keeps its own colour. Same dtype as ``c``."""
    if c.ndim != 3:
        raise ValueError(f"compressed_local needs planar (C, H, W) colour, got shape {c.shape}")
    h, w = c.shape[1:]
    p = np.pad(c, ((0, 0), (1, 1), (1, 1)))
    top = np.zeros_like(c)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy != 1 or dx != 1:
                np.maximum(top, p[:, dy:dy + h, dx:dx + w], out=top)
    return np.minimum(c, top)
