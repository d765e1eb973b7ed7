"""Named pipeline presets: "ours" (the defaults) and "paper", the choices of the LBF authors' released code.

Kalantari, Bako and Sen 2015, "A Machine Learning Approach for Filtering Monte Carlo Noise" (ACM TOG 34(4)),
and the authors' public implementation of it. Where our pipeline differs from that code, each difference is
one field of lbf.features.config.FeatureConfig or lbf.filter.config.FilterConfig; the "paper" preset sets all
of them to the authors' choice (docs/features.md and docs/filter.md, "Presets"; the ablation rows in
docs/benchmarks.md). A trained model carries the resolved fields (its checkpoint and ONNX metadata), not the
preset's name, so lbf denoise / lbf evaluate reproduce its pipeline without flags.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Final

from lbf.features.config import FeatureConfig
from lbf.filter.config import MAX_EXPONENT_CUTOFF, FilterConfig

PRESETS: Final[tuple[str, ...]] = ("ours", "paper")

#: FeatureConfig fields of the "paper" preset (the authors' preprocessing).
PAPER_FEATURES: Final[dict[str, Any]] = {
    "color_spike_test": "variance",   # 1. test and replace the colour variance only ...
    "spike_ddof": 1,                  #    ... against the sample (n - 1) std
    "mad": "per_channel",             # 2. mirrored 8x8 blocks, even-aligned 2x2 means, 3x3 max, then channel mean
    "prefilter_count_outside": True,  # 4. NL-means prefilter means over the full patch / weight windows
}
#: FilterConfig fields of the "paper" preset (the authors' filter and post-filter step).
PAPER_FILTER: Final[dict[str, Any]] = {
    "output_spike_ddof": 1,            # 3. post-filter spike test with the sample std ...
    "output_spike_min_neighbours": 3,  #    ... at every pixel, image corners included
    "spatial": "mean_position",        # 5. spatial term of the mean sample raster positions
    "exponent_cutoff": MAX_EXPONENT_CUTOFF,  # 6. no exponent cutoff (float32's normal range ends at exp(-87))
    "color_coefficient": 0.01,         #    and the colour coefficient 0.01 (ours 1/98)
    "color_distance": "linear",        # 7. the colour term on the linear colour (ours: compressed, trained with auto)
    "albedo_demodulation": False,      # 8. the colour itself is filtered (ours: divided by the albedo first)
    "output_spike_space": "output",    #    and its spikes tested there (ours: in the demodulated output)
    "variant": "bilateral",            # 9. the constant colour coefficient (ours: a learned per-pixel weight,
    "color_guard_radius": 0,           #    floored and guarded near bright pixels)
}
#: Training fields of the "paper" preset outside the two configs: the paper's network (one hidden layer of 10).
PAPER_NETWORK: Final[dict[str, Any]] = {"hidden": (10,)}
#: FilterConfig fields of "ours" that differ from FilterConfig's defaults. The defaults stay off so that a model
#: or method that does not ask for them (the fixed-θ ablation, models exported before them) runs without them;
#: lbf train's default recipe turns them on.
OURS_FILTER: Final[dict[str, Any]] = {"albedo_demodulation": True, "variant": "bilateral_color",
                                      "color_guard_radius": 6, "output_spike_space": "demodulated"}


def _check(name: str) -> None:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")


def feature_fields(name: str) -> dict[str, Any]:
    """The FeatureConfig fields preset ``name`` sets (empty for "ours": the defaults)."""
    _check(name)
    return dict(PAPER_FEATURES) if name == "paper" else {}


def filter_fields(name: str) -> dict[str, Any]:
    """The FilterConfig fields preset ``name`` sets (OURS_FILTER for "ours", PAPER_FILTER for "paper")."""
    _check(name)
    return dict(PAPER_FILTER) if name == "paper" else dict(OURS_FILTER)


def feature_config(name: str, **override: Any) -> FeatureConfig:
    return FeatureConfig(**{**feature_fields(name), **override})


def filter_config(name: str, **override: Any) -> FilterConfig:
    return FilterConfig(**{**filter_fields(name), **override})


def preset_of(features: FeatureConfig, filt: FilterConfig) -> str:
    """"ours" or "paper" when every preset field of the two configs has that preset's value, else "custom"."""
    for name in PRESETS:
        f_ref, g_ref = feature_config(name), filter_config(name)
        if features == f_ref and all(getattr(filt, k) == getattr(g_ref, k)
                                     for k in (*PAPER_FILTER, *filter_fields(name))):
            return name
    return "custom"


def differences(name: str = "paper") -> list[tuple[str, str, Any, Any]]:
    """(config class, field, default, preset value) of every field preset ``name`` changes."""
    rows = []
    for cls, fields in ((FeatureConfig, feature_fields(name)), (FilterConfig, filter_fields(name))):
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        rows += [(cls.__name__, k, defaults[k], v) for k, v in fields.items()]
    return rows
