"""The channel vocabulary: the one place that spells feature and channel names.

Every other module refers to features through the constants here, never by
writing a channel string itself.

Primary features (18 floats per pixel), in LBF order:

=============  ==========  ===================================================
feature        components  meaning
=============  ==========  ===================================================
``screen``     X, Y        mean raster position of the samples, in pixels
``color``      R, G, B     linear HDR radiance
``world``      X, Y, Z     first intersection, scene units
``normal``     X, Y, Z     shading normal at the first intersection
``texture1``   R, G, B     albedo at the first intersection, in [0, 1]
``texture2``   R, G, B     albedo at the second intersection, in [0, 1]
``visibility`` V           1 if direct light at the first hit is > 0, else 0
=============  ==========  ===================================================

Per-pixel statistics stored for every feature: ``mean`` (over all samples),
``var`` (variance of the mean, M2/(n(n-1))), ``half0`` and ``half1`` (means of
the first and second spp/2 samples).

An EXR channel is named ``{feature}.{stat}.{component}``, e.g. ``color.mean.R``.
Adaptively sampled buffers add one channel, ``spp``: the per-pixel sample count
(float32, even integers >= 2); without it a file is uniform at its header ``spp``.
"""
from __future__ import annotations

from typing import Final

SCREEN: Final = "screen"
COLOR: Final = "color"
WORLD: Final = "world"
NORMAL: Final = "normal"
TEXTURE1: Final = "texture1"
TEXTURE2: Final = "texture2"
VISIBILITY: Final = "visibility"

#: Primary features in LBF order, with their component names.
PRIMARY_FEATURES: Final[dict[str, tuple[str, ...]]] = {
    SCREEN: ("X", "Y"),
    COLOR: ("R", "G", "B"),
    WORLD: ("X", "Y", "Z"),
    NORMAL: ("X", "Y", "Z"),
    TEXTURE1: ("R", "G", "B"),
    TEXTURE2: ("R", "G", "B"),
    VISIBILITY: ("V",),
}

#: The five feature groups LBF computes secondary features for, in order.
SECONDARY_GROUPS: Final[tuple[str, ...]] = (WORLD, NORMAL, TEXTURE1, TEXTURE2, VISIBILITY)

MEAN: Final = "mean"
VAR: Final = "var"
HALF0: Final = "half0"
HALF1: Final = "half1"
#: Per-pixel sample count channel of a noisy buffer file (optional: absent = uniform spp).
SPP_CHANNEL: Final = "spp"
#: Statistics stored per feature in a noisy buffer file.
STATS: Final[tuple[str, ...]] = (MEAN, VAR, HALF0, HALF1)
#: Statistics stored in a reference file (colour only).
REFERENCE_STATS: Final[tuple[str, ...]] = (MEAN, VAR)

#: Names of the 36 secondary features, in network-input order (the LBF paper's order; docs/features.md).
SECONDARY_FEATURE_NAMES: Final[tuple[str, ...]] = (
    tuple(f"mad_noise.{g}" for g in SECONDARY_GROUPS)
    + tuple(f"mean_block1.{g}" for g in SECONDARY_GROUPS)
    + tuple(f"std_block1.{g}" for g in SECONDARY_GROUPS)
    + tuple(f"mean_block7.{g}" for g in SECONDARY_GROUPS)
    + tuple(f"std_block7.{g}" for g in SECONDARY_GROUPS)
    + tuple(f"mean_abs_dev.{g}" for g in SECONDARY_GROUPS)
    + ("sampling_rate",)
    + tuple(f"gradient.{g}" for g in SECONDARY_GROUPS)
)
assert len(SECONDARY_FEATURE_NAMES) == 36
#: Colour-noise features appended after the 36 when FeatureConfig.color_features is on (not in the LBF paper:
#: its network never sees the colour; lbf.features.color, docs/features.md "Colour features").
COLOR_FEATURE_NAMES: Final[tuple[str, ...]] = (
    "color.rel_noise", "color.rel_noise_block7", "color.rel_contrast_block7",
    "color.snr_block7", "color.snr_block21", "color.gradient_snr",
)


def secondary_feature_names(color_features: bool = False, context_radius: int = 0) -> tuple[str, ...]:
    """The network's input names, in order: the 36 paper features, then COLOR_FEATURE_NAMES if asked, then
    with ``context_radius`` r > 0 the (2r+1)² box mean of each of those, named ``<name>.box<2r+1>``."""
    base = SECONDARY_FEATURE_NAMES + (COLOR_FEATURE_NAMES if color_features else ())
    if context_radius:
        base += tuple(f"{n}.box{2 * context_radius + 1}" for n in base)
    return base

#: Names of the network outputs (filter parameters), in order.
THETA_NAMES: Final[tuple[str, ...]] = ("spatial",) + SECONDARY_GROUPS
#: Extra output predicted by the NL-means-colour filter variant.
THETA_NLM_COLOR: Final = "nlm_color"
#: Extra output of the "bilateral_color" variant: a per-pixel factor on the bilateral colour coefficient λ.
THETA_COLOR_WEIGHT: Final = "color_weight"
#: Last output of a filter with a noisy blend (FilterConfig.noisy_blend): β with the output's share
#: α = 1 − exp(−β) of the filtered colour, the rest the pixel's own noisy colour (lbf.filter.blend).
THETA_NOISY_BLEND: Final = "noisy_blend"

#: Per-sample record channels (RPF input), in storage order.
SAMPLE_CHANNELS: Final[tuple[str, ...]] = (
    "screen.X", "screen.Y",
    "color.R", "color.G", "color.B",
    "world.X", "world.Y", "world.Z",
    "normal.X", "normal.Y", "normal.Z",
    "texture1.R", "texture1.G", "texture1.B",
    "texture2.R", "texture2.G", "texture2.B",
    "visibility.V",
    "lens.U", "lens.V",
    "time.T",
    "light.U", "light.V",
)
#: Random-parameter channels among SAMPLE_CHANNELS (RPF's "random parameters").
SAMPLE_RANDOM_CHANNELS: Final[tuple[str, ...]] = ("lens.U", "lens.V", "time.T", "light.U", "light.V")

# Colour components as written in RGB output files.
RGB: Final[tuple[str, str, str]] = ("R", "G", "B")


def channel_name(feature: str, stat: str, component: str) -> str:
    """EXR channel name of one component of one statistic of a feature."""
    return f"{feature}.{stat}.{component}"


def stat_key(feature: str, stat: str) -> str:
    """Key of one statistic of one feature, e.g. ``'color.mean'`` (PixelBuffers.loaded, method reads)."""
    return f"{feature}.{stat}"


def feature_channels(feature: str, stat: str) -> list[str]:
    """All EXR channel names of ``feature``'s statistic ``stat``, in component order."""
    if feature not in PRIMARY_FEATURES:
        raise KeyError(f"unknown feature {feature!r}; known: {', '.join(PRIMARY_FEATURES)}")
    return [channel_name(feature, stat, c) for c in PRIMARY_FEATURES[feature]]


def buffer_channels() -> list[str]:
    """Every channel a noisy buffer file must hold."""
    return [ch for f in PRIMARY_FEATURES for s in STATS for ch in feature_channels(f, s)]


def sample_channel_index(name: str) -> int:
    """Index of a per-sample channel (e.g. ``'lens.U'``) in SAMPLE_CHANNELS."""
    return SAMPLE_CHANNELS.index(name)


def sample_feature_slice(feature: str) -> slice:
    """Slice of SAMPLE_CHANNELS holding ``feature``'s components (e.g. ``'world'``)."""
    idx = [i for i, n in enumerate(SAMPLE_CHANNELS) if n.split(".")[0] == feature]
    if not idx:
        raise KeyError(f"no per-sample channels for {feature!r}")
    return slice(idx[0], idx[-1] + 1)
