"""In-memory buffers: per-pixel feature statistics, references and per-sample records.

All images are float32, HWC (height, width, channels) numpy arrays.
"""
from __future__ import annotations

from lbf.errors import LbfError

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from lbf import channels as ch


#: Every ``"feature.stat"`` key of a full set of buffers (channels.stat_key), in feature then STATS order.
ALL_STAT_KEYS: tuple[str, ...] = tuple(ch.stat_key(f, s) for f in ch.PRIMARY_FEATURES for s in ch.STATS)


class BufferError(LbfError, ValueError):
    """A buffer (in memory or on disk) is malformed; the message names file and channel."""


@dataclass(frozen=True)
class FeatureStats:
    """Per-pixel statistics of one primary feature.

    Each array is float32 of shape (H, W, C), C the feature's component count.
    ``var`` is the variance of the pixel mean (>= 0); ``half0``/``half1`` are
    the means of the first and second spp/2 samples. In buffers read in part
    (``PixelBuffers.loaded``) a statistic that was not read is None.
    """

    mean: np.ndarray | None
    var: np.ndarray | None
    half0: np.ndarray | None
    half1: np.ndarray | None

    def stat(self, name: str) -> np.ndarray:
        """The array of statistic ``name`` (one of channels.STATS); BufferError if it was not read."""
        value = getattr(self, name)
        if value is None:
            raise BufferError(f"statistic {name!r} was not read (buffers read in part)")
        return value

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> "FeatureStats":
        return FeatureStats(*(None if getattr(self, s) is None else np.ascontiguousarray(getattr(self, s)[y0:y1, x0:x1])
                              for s in ch.STATS))


@dataclass(frozen=True)
class SampleRecords:
    """Per-sample records for RPF.

    ``data`` is float32 of shape (H, W, S, len(channels.SAMPLE_CHANNELS)); S = spp.
    Screen positions are absolute raster coordinates in pixels; random
    parameters are in [0, 1).
    """

    data: np.ndarray

    def channel(self, name: str) -> np.ndarray:
        """(H, W, S) array of one per-sample channel, e.g. ``'lens.U'``."""
        return self.data[..., ch.sample_channel_index(name)]

    def feature(self, name: str) -> np.ndarray:
        """(H, W, S, C) array of one feature's per-sample components."""
        return self.data[..., ch.sample_feature_slice(name)]

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> "SampleRecords":
        return SampleRecords(np.ascontiguousarray(self.data[y0:y1, x0:x1]))


@dataclass(frozen=True)
class PixelBuffers:
    """A noisy render: statistics of every primary feature.

    ``features`` maps every name in channels.PRIMARY_FEATURES to its FeatureStats.
    ``spp`` is the samples per pixel: the count of every pixel for a uniform render
    (``spp_map`` None; an even int >= 2), else the mean of ``spp_map``.
    ``spp_map`` (optional) is the (H, W) float32 per-pixel sample count of an
    adaptively sampled render: even integers >= 2; each half buffer holds half of
    a pixel's samples and ``var`` is the variance of the mean with that pixel's n.
    ``attributes`` holds header metadata (seed, scene id, renderer, version...).
    ``loaded`` (optional) marks buffers read in part, for a method that declares what
    it reads (lbf.methods.method_reads): the set of ``"feature.stat"`` keys
    (channels.stat_key) that hold data; ``color.mean`` is always among them. A
    feature with none of its statistics loaded is absent from ``features``, a
    statistic not loaded is None. None (the default): every statistic is present.
    """

    features: dict[str, FeatureStats]
    spp: int | float
    attributes: dict[str, Any] = field(default_factory=dict)
    samples: SampleRecords | None = None
    spp_map: np.ndarray | None = None
    loaded: frozenset[str] | None = None

    def __post_init__(self) -> None:
        validate_buffers(self)

    def __getitem__(self, feature: str) -> FeatureStats:
        if feature not in self.features and self.loaded is not None and feature in ch.PRIMARY_FEATURES:
            raise BufferError(f"{self.attributes.get('path', 'buffers')}: feature {feature!r} was not read "
                              f"(read in part: {', '.join(sorted(self.loaded))})")
        return self.features[feature]

    @property
    def height(self) -> int:
        return self.features[ch.COLOR].mean.shape[0]

    @property
    def width(self) -> int:
        return self.features[ch.COLOR].mean.shape[1]

    @property
    def color(self) -> np.ndarray:
        """(H, W, 3) float32 noisy colour mean."""
        return self.features[ch.COLOR].mean

    @property
    def pixel_spp(self) -> np.ndarray:
        """(H, W) float32 sample count of every pixel (a constant map for a uniform render)."""
        if self.spp_map is not None:
            return self.spp_map
        return np.full((self.height, self.width), float(self.spp), np.float32)

    @property
    def is_uniform(self) -> bool:
        """True when every pixel has the same sample count."""
        return self.spp_map is None or bool((self.spp_map == self.spp_map.flat[0]).all())

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> "PixelBuffers":
        """A rectangular sub-image [y0:y1, x0:x1] (screen positions stay absolute)."""
        spp_map = None if self.spp_map is None else np.ascontiguousarray(self.spp_map[y0:y1, x0:x1])
        return replace(
            self,
            features={k: v.crop(y0, y1, x0, x1) for k, v in self.features.items()},
            samples=None if self.samples is None else self.samples.crop(y0, y1, x0, x1),
            spp=self.spp if spp_map is None else mean_spp(spp_map),
            spp_map=spp_map,
        )


def mean_spp(spp_map: np.ndarray) -> int | float:
    """Mean of a per-pixel sample count map: an int when it is a whole number, else a float."""
    m = float(np.asarray(spp_map, np.float64).mean())
    return int(m) if m.is_integer() else m


def validate_spp_map(spp_map: Any, hw: tuple[int, int], where: str = "buffers") -> None:
    """Check a per-pixel count map: (H, W) float32, even integers >= 2."""
    _check_array(spp_map, ch.SPP_CHANNEL, hw, where)
    if spp_map.size and ((spp_map < 2).any() or (np.mod(spp_map, 2) != 0).any()):
        bad = spp_map[(spp_map < 2) | (np.mod(spp_map, 2) != 0)]
        raise BufferError(f"{where}: channel {ch.SPP_CHANNEL} holds {bad.size} counts that are not even "
                          f"integers >= 2 (e.g. {float(bad.flat[0]):g})")


@dataclass(frozen=True)
class Reference:
    """A high-spp reference: colour mean and variance of the mean, each (H, W, 3) float32."""

    mean: np.ndarray
    var: np.ndarray
    spp: int
    attributes: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, arr in (("color.mean", self.mean), ("color.var", self.var)):
            _check_array(arr, name, (None, None, 3), "reference")
        if self.mean.shape != self.var.shape:
            raise BufferError(f"reference: color.mean {self.mean.shape} and color.var {self.var.shape} differ in shape")


def _check_array(arr: Any, name: str, shape: tuple, where: str) -> None:
    if not isinstance(arr, np.ndarray):
        raise BufferError(f"{where}: {name} is {type(arr).__name__}, expected a numpy array")
    if arr.dtype != np.float32:
        raise BufferError(f"{where}: {name} has dtype {arr.dtype}, expected float32")
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "x".join("*" if s is None else str(s) for s in shape)
        raise BufferError(f"{where}: {name} has shape {arr.shape}, expected {want}")
    if arr.size and not np.isfinite(arr).all():
        bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
        raise BufferError(f"{where}: {name} holds {bad} NaN/Inf values")


def validate_spp(spp: Any, where: str = "buffers") -> int:
    """Check spp is an even integer >= 2 (half buffers need it) and return it."""
    try:
        value = int(spp)
    except (TypeError, ValueError):
        raise BufferError(f"{where}: spp {spp!r} is not an integer") from None
    if value != spp and not (isinstance(spp, str) and str(value) == spp.strip()):
        raise BufferError(f"{where}: spp {spp!r} is not an integer")
    if value < 2 or value % 2:
        raise BufferError(f"{where}: spp is {value}; LBF needs an even spp >= 2 for its half buffers")
    return value


def validate_buffers(buffers: PixelBuffers, where: str | None = None) -> None:
    """Raise BufferError naming the first problem: missing feature, shape, dtype, NaN/Inf, spp."""
    where = where or str(buffers.attributes.get("path", "buffers"))
    if buffers.spp_map is None:
        validate_spp(buffers.spp, where)
    loaded = buffers.loaded
    if loaded is not None:
        unknown = sorted(k for k in loaded if k not in ALL_STAT_KEYS)
        if unknown or ch.stat_key(ch.COLOR, ch.MEAN) not in loaded:
            raise BufferError(f"{where}: loaded statistics {sorted(loaded)} must be 'feature.stat' keys "
                              f"including {ch.stat_key(ch.COLOR, ch.MEAN)}" + (f" (unknown: {unknown})" if unknown else ""))
    wanted = [f for f in ch.PRIMARY_FEATURES
              if loaded is None or any(ch.stat_key(f, s) in loaded for s in ch.STATS)]
    missing = [f for f in wanted if f not in buffers.features]
    if missing:
        raise BufferError(f"{where}: missing features {', '.join(missing)}")
    extra = [f for f in buffers.features if f not in wanted]
    if extra:
        raise BufferError(f"{where}: features {', '.join(extra)} are not among the loaded statistics")
    h, w = buffers.features[ch.COLOR].stat(ch.MEAN).shape[:2]
    for feat in wanted:
        comps = ch.PRIMARY_FEATURES[feat]
        fs = buffers.features[feat]
        for stat in ch.STATS:
            arr = getattr(fs, stat)
            if loaded is not None and ch.stat_key(feat, stat) not in loaded:
                if arr is not None:
                    raise BufferError(f"{where}: {feat}.{stat} holds data but is not among the loaded statistics")
                continue
            _check_array(arr, f"{feat}.{stat}", (h, w, len(comps)), where)
        if fs.var is not None and (fs.var < 0).any():
            raise BufferError(f"{where}: {feat}.var has negative values")
    if buffers.spp_map is not None:
        validate_spp_map(buffers.spp_map, (h, w), where)
        if not np.isclose(float(buffers.spp), float(mean_spp(buffers.spp_map)), rtol=1e-6, atol=0):
            raise BufferError(f"{where}: spp {buffers.spp} is not the mean {mean_spp(buffers.spp_map)} "
                              f"of channel {ch.SPP_CHANNEL}")
    if buffers.samples is not None:
        if not buffers.is_uniform:
            raise BufferError(f"{where}: per-sample records need the same sample count in every pixel")
        n = int(buffers.pixel_spp.flat[0]) if buffers.spp_map is not None else int(buffers.spp)
        _check_array(buffers.samples.data, "samples", (h, w, n, len(ch.SAMPLE_CHANNELS)), where)


def buffers_from_arrays(arrays: dict[str, np.ndarray], spp: int | float, attributes: dict[str, Any] | None = None,
                        samples: np.ndarray | None = None, spp_map: np.ndarray | None = None,
                        loaded: frozenset[str] | None = None) -> PixelBuffers:
    """Build PixelBuffers from ``{'color.mean': (H,W,3), ...}`` arrays (cast to float32).

    ``spp_map``: optional (H, W) per-pixel counts; then ``spp`` is ignored and set to their mean.
    ``loaded``: build buffers in part (see PixelBuffers.loaded): only these keys are needed.
    """
    feats = {}
    for feat in ch.PRIMARY_FEATURES:
        keys = [ch.stat_key(feat, stat) for stat in ch.STATS]
        if loaded is not None and not any(k in loaded for k in keys):
            continue
        stats = []
        for key in keys:
            if loaded is not None and key not in loaded:
                stats.append(None)
                continue
            if key not in arrays:
                raise BufferError(f"{(attributes or {}).get('path', 'buffers')}: missing {key}")
            stats.append(np.ascontiguousarray(arrays[key], dtype=np.float32))
        feats[feat] = FeatureStats(*stats)
    recs = None if samples is None else SampleRecords(np.ascontiguousarray(samples, dtype=np.float32))
    loaded = None if loaded is None else frozenset(loaded)
    if spp_map is not None:
        spp_map = np.ascontiguousarray(spp_map, dtype=np.float32)
        return PixelBuffers(feats, mean_spp(spp_map), dict(attributes or {}), recs, spp_map, loaded)
    return PixelBuffers(feats, int(spp), dict(attributes or {}), recs, loaded=loaded)
