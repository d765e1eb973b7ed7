"""RPF baseline: random parameter filtering (Sen & Darabi 2012), on per-sample records.

Registry name ``"rpf"`` (needs_samples=True). Numba kernel in lbf.baselines._rpf_kernels; no torch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lbf import channels as ch
from lbf.buffers import BufferError, PixelBuffers

#: Box sizes of the public port (the default) and of the paper.
PORT_BOXES = (45, 30, 15, 5)
PAPER_BOXES = (55, 35, 17, 7)


@dataclass(frozen=True)
class RPFParams:
    """RPF settings; the defaults are the public port's (see docs/baselines.md)."""

    boxes: tuple[int, ...] = field(default=PORT_BOXES, metadata={
        "help": "box size per iteration (port 45 30 15 5; paper 55 35 17 7)"})
    sigma2: float = field(default=0.05, metadata={"help": "filter variance sigma^2 of the weights"})
    color_clamp: float = field(default=10.0, metadata={
        "help": "sample colours are clamped at this value on load, as in the port (biases highlights); <= 0: off"})
    sample_fraction: float = field(default=1.0, metadata={
        "help": "fraction of the published neighbour-sample count (b^2 s/3, then b^2 s/2); < 1 is a reduced setting"})
    seed: int = field(default=0, metadata={"help": "seed of the neighbour sampling"})

    def __post_init__(self) -> None:
        if not self.boxes or any(int(b) < 1 for b in self.boxes):
            raise ValueError(f"RPF boxes must be positive sizes, got {self.boxes}")
        if self.sigma2 <= 0:
            raise ValueError(f"RPF sigma2 must be > 0, got {self.sigma2}")
        if not 0 < self.sample_fraction <= 1:
            raise ValueError(f"RPF sample_fraction must be in (0, 1], got {self.sample_fraction}")

    @classmethod
    def reduced(cls) -> "RPFParams":
        """The named reduced setting 'rpf-reduced': a quarter of the published neighbour samples."""
        return cls(sample_fraction=0.25)


@dataclass(frozen=True)
class RPFResult:
    """Image plus per-iteration diagnostics: ``wrc`` (T, H, W) colour dependency on the random
    parameters W^r_c (mean over channels) and ``alpha`` (T, H, W, 3) colour weights, float32."""

    image: np.ndarray
    wrc: np.ndarray
    alpha: np.ndarray


class RPFDenoiser:
    """Random parameter filtering of Sen and Darabi, "On Filtering the Noise from the Random Parameters
    in Monte Carlo Rendering", ACM TOG 31(3), 2012.

    Per iteration (box sizes 45/30/15/5 of the public port by default, the paper's 55/35/17/7 via
    ``boxes``): Gaussian neighbour-sample gathering in the box, clustering on first-hit features,
    z-scores, mutual-information dependencies of colour and features on the random parameters
    (lens u/v, time, light u/v) vs screen position, alpha/beta weights, a cross-bilateral filter of
    every sample, clamping at mean + 0.5 std per pixel; the output is the mean of the pixel's samples.

    Differences from the paper: fixed spp (final pass only); features are first-hit world position,
    normal, texture1 and second-hit texture2 (our records hold no second-hit position); colours are
    clamped at ``color_clamp`` on load as in the port; weights and MI use the original sample values,
    the filter averages the previous iteration's colours. With no random effect in a scene RPF reduces
    to a feature-guided bilateral filter.
    """

    name = "rpf"
    needs_samples = True

    def __init__(self, *, params: RPFParams | None = None, **overrides: object):
        base = params or RPFParams()
        if "boxes" in overrides:
            overrides["boxes"] = tuple(int(b) for b in overrides["boxes"])  # type: ignore[union-attr]
        self.params = RPFParams(**{**base.__dict__, **overrides}) if overrides else base

    def denoise(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W, 3) float32 filtered colour; raises BufferError without per-sample records."""
        return self.denoise_with_diagnostics(buffers).image

    def denoise_with_diagnostics(self, buffers: PixelBuffers) -> RPFResult:
        """Filter and also return the per-iteration dependency weights (see RPFResult)."""
        from lbf.baselines import _rpf_kernels as k

        if buffers.samples is None:
            where = buffers.attributes.get("path", "buffers")
            raise BufferError(f"{where}: RPF needs per-sample records (spp*.samples.npz), none were loaded")
        p = self.params
        rec = buffers.samples
        col = np.maximum(rec.feature(ch.COLOR), 0.0)
        if p.color_clamp > 0:
            col = np.minimum(col, p.color_clamp)
        packed = np.ascontiguousarray(np.concatenate(
            [rec.feature(ch.SCREEN), col] + [rec.feature(f) for f in (ch.WORLD, ch.NORMAL, ch.TEXTURE1, ch.TEXTURE2)]
            + [np.stack([rec.channel(c) for c in ch.SAMPLE_RANDOM_CHANNELS], -1)], -1), np.float32)
        h, w = buffers.height, buffers.width
        nt = len(p.boxes)
        wrc = np.zeros((nt, h, w))
        alpha = np.zeros((nt, h, w, 3))
        cur = np.ascontiguousarray(col, np.float64)
        for t, box in enumerate(p.boxes):
            count_div = 3.0 if t < 2 else 2.0
            cur = k.rpf_iteration(t, int(box), count_div, float(p.sample_fraction), float(p.sigma2), int(p.seed),
                                  packed, cur, wrc[t], alpha[t])
        image = cur.mean(axis=2).astype(np.float32)
        return RPFResult(image, wrc.astype(np.float32), alpha.astype(np.float32))
