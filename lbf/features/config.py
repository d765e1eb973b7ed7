"""Switches of the LBF preprocessing (lbf.features.prepare_inputs) where our pipeline and the LBF authors'
released code differ; the defaults are ours, lbf.presets names the authors' choices ("paper")."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

#: Pre-filter spike tests: "mean_and_variance" (ours: the colour mean's window test, a flagged pixel gets the
#: 3x3 median of its mean and variance, then the same test on the colour variance alone) or "variance" (the
#: LBF authors' code: only the colour variance is tested and replaced; the colour mean is left as rendered).
COLOR_SPIKE_TESTS: Final[tuple[str, ...]] = ("mean_and_variance", "variance")
#: MAD noise feature: "group" (ours: per channel median |HH| over the 8x8 block shifted inside the image, the
#: group's channel mean, then the mean over the 2x2 block [y, y+1] x [x, x+1] and a 3x3 max) or "per_channel"
#: (the LBF authors' code: the 8x8 block mirrored at the image border, the mean over the fixed 2x2 block of
#: even-aligned pixels and the 3x3 max per channel, then the group's channel mean).
MAD_MODES: Final[tuple[str, ...]] = ("group", "per_channel")
#: Largest box radius of the context features (FeatureConfig.context_radius): the tiles' halo grows by it.
MAX_CONTEXT_RADIUS: Final = 16


@dataclass(frozen=True)
class FeatureConfig:
    """The preprocessing's interpretation switches (docs/features.md, "Presets")."""

    color_spike_test: str = field(default="mean_and_variance", metadata={
        "help": "pre-filter spike removal: 'mean_and_variance' (test the colour mean, replace mean and variance, "
                "then test the variance; ours) or 'variance' (test and replace the colour variance only; LBF "
                "authors' code)", "choices": COLOR_SPIKE_TESTS})
    spike_ddof: int = field(default=0, metadata={
        "help": "pre-filter spike tests: the window's standard deviation with 1/(n - ddof) (0: population, ours; "
                "1: sample std, LBF authors' code)"})
    mad: str = field(default="group", metadata={
        "help": "MAD noise feature: 'group' (ours) or 'per_channel' (mirrored 8x8 blocks, even-aligned 2x2 means "
                "and the 3x3 max per channel, then the channel mean; LBF authors' code)", "choices": MAD_MODES})
    prefilter_count_outside: bool = field(default=False, metadata={
        "help": "NL-means feature prefilter: divide the 7x7 patch and 5x5 weight means by the full window size, "
                "out-of-image positions counted as 0 (LBF authors' code); default: by the in-image count"})
    color_features: bool = field(default=False, metadata={
        "help": "append 6 colour-noise features to the 36 (relative noise of the pixel and of its 7x7 block, "
                "the block's relative contrast, local variation over expected noise at 7x7 and 21x21, the "
                "gradient over the noise; not in the LBF paper, whose network never sees the colour; "
                "docs/features.md)"})
    context_radius: int = field(default=0, metadata={
        "help": "with R > 0, append the (2R+1)x(2R+1) box mean of every network input (the 36, and the colour "
                "features if on), doubling the inputs: the network sees its neighbourhood, not only its pixel "
                "(not in the LBF paper; docs/features.md, \"Context features\"); 0: off"})

    def __post_init__(self) -> None:
        if self.color_spike_test not in COLOR_SPIKE_TESTS:
            raise ValueError(f"color_spike_test must be one of {', '.join(COLOR_SPIKE_TESTS)}, "
                             f"got {self.color_spike_test!r}")
        if self.spike_ddof not in (0, 1):
            raise ValueError(f"spike_ddof must be 0 or 1, got {self.spike_ddof!r}")
        if self.mad not in MAD_MODES:
            raise ValueError(f"mad must be one of {', '.join(MAD_MODES)}, got {self.mad!r}")
        if not isinstance(self.prefilter_count_outside, bool):
            raise ValueError(f"prefilter_count_outside must be a bool, got {self.prefilter_count_outside!r}")
        if not isinstance(self.color_features, bool):
            raise ValueError(f"color_features must be a bool, got {self.color_features!r}")
        if isinstance(self.context_radius, bool) or not isinstance(self.context_radius, int) or \
                not 0 <= self.context_radius <= MAX_CONTEXT_RADIUS:
            raise ValueError(f"context_radius must be an int in 0..{MAX_CONTEXT_RADIUS}, got {self.context_radius!r}")

    @property
    def feature_names(self) -> tuple[str, ...]:
        """The secondary features prepare_inputs computes with this config (the network's inputs), in order."""
        from lbf.channels import secondary_feature_names

        return secondary_feature_names(self.color_features, self.context_radius)
