"""Per-pixel choice among scaled filter parameters, by the filter's own error estimate ('lbf-select').

The network predicts one θ per pixel; on scenes unlike its training data that θ smooths too much or too
little. Scaling every parameter of a pixel by s multiplies its whole exponent by s, so the weights become
w^s: s < 1 smooths more, s > 1 less. The method filters the image with each candidate scale and blends the
candidates per pixel by how small their error is expected to be.

The error estimate is the cross half-buffer one of NFOR (Bitterli et al. 2016, "Nonlinearly Weighted
First-order Regression for Denoising Monte Carlo Renderings"): the colour's two half buffers A and B hold
independent samples, so a filter run on A alone, f_A, is independent of B's colour, and
E[(f_A - c_B)^2] = MSE(f_A) + Var(c_B). The variance term is the same for every candidate, so only the
differences between candidates matter. f_A has twice the noise of the full filter; subtracting
(f_A - f_B)^2 / 4 (an estimate of half f_A's variance) turns it into an estimate for the full-sample filter.
The per-pixel estimates are noisy: each is box-averaged over a (2r+1)^2 window before the candidates are
weighted by a soft minimum, exp(-(e_k - min e) / (tau * mean |e|)).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Candidate scales of θ (the first is the network's own), the estimate's smoothing radius and the
#: soft minimum's temperature: chosen on a validation set of the training families (docs/benchmarks.md,
#: "Issue 12: per-pixel selection among scaled θ").
DEFAULT_SCALES: tuple[float, ...] = (1.0, 0.5, 2.0)
DEFAULT_RADIUS = 5
DEFAULT_TAU = 0.05
#: relMSE's ε: the estimates are relative to the first candidate's output, as the loss and the metric are
_EPS = 0.01


@dataclass(frozen=True)
class SelectionConfig:
    """How 'lbf-select' picks among scaled θ per pixel."""

    scales: tuple[float, ...] = field(default=DEFAULT_SCALES, metadata={
        "help": "candidate factors of the network's θ (1 = the network's own; < 1 smooths more)"})
    radius: int = field(default=DEFAULT_RADIUS, metadata={
        "help": "the error estimates are box-averaged over (2r+1)^2 pixels before the candidates are weighted"})
    tau: float = field(default=DEFAULT_TAU, metadata={
        "help": "soft-minimum temperature, relative to the mean |estimate| at the pixel (-> 0: the argmin)"})

    def __post_init__(self) -> None:
        scales = tuple(float(s) for s in self.scales)
        object.__setattr__(self, "scales", scales)
        if not scales or any(not np.isfinite(s) or s <= 0 for s in scales):
            raise ValueError(f"selection scales must be finite and > 0, got {self.scales}")
        if int(self.radius) != self.radius or self.radius < 0:
            raise ValueError(f"selection radius must be an integer >= 0, got {self.radius}")
        if not np.isfinite(self.tau) or self.tau <= 0:
            raise ValueError(f"selection tau must be > 0, got {self.tau}")


def cross_half_error(out_a: np.ndarray, out_b: np.ndarray, half_a: np.ndarray, half_b: np.ndarray,
                     reference_output: np.ndarray) -> np.ndarray:
    """(H, W) float64 relative error estimate of one candidate, up to a term common to all candidates.

    ``out_a`` / ``out_b``: (H, W, 3) the candidate's filter run on half buffer A / B alone; ``half_a`` /
    ``half_b``: (H, W, 3) the half buffers' colour means; ``reference_output``: (H, W, 3) the output the
    estimate is made relative to (the first candidate's full output, the same for every candidate).
    Returns the mean over RGB of [((f_A - c_B)^2 + (f_B - c_A)^2) / 2 - (f_A - f_B)^2 / 4] / (out^2 + 0.01);
    it can be negative (the dropped Var(c) term is what makes it an MSE).
    """
    fa, fb = np.asarray(out_a, np.float64), np.asarray(out_b, np.float64)
    ca, cb = np.asarray(half_a, np.float64), np.asarray(half_b, np.float64)
    err = ((fa - cb) ** 2 + (fb - ca) ** 2) / 2.0 - (fa - fb) ** 2 / 4.0
    den = np.asarray(reference_output, np.float64) ** 2 + _EPS
    return (err / den).mean(axis=2)


def blend_weights(errors: np.ndarray, radius: int, tau: float) -> np.ndarray:
    """(K, H, W) float64 per-pixel weights of K candidates (summing to 1) from their (K, H, W) estimates.

    Each estimate is box-averaged over the in-image part of a (2 radius + 1)^2 window, then the weights are
    the soft minimum exp(-(e_k - min_k e) / (tau * mean_k |e_k|)), normalised; equal estimates, equal weights.
    """
    from lbf.features._kernels import box_mean

    e = np.asarray(errors, np.float64)
    if e.ndim != 3 or e.shape[0] < 1:
        raise ValueError(f"errors must be (K, H, W) with K >= 1, got {e.shape}")
    if radius > 0:
        e = box_mean(np.ascontiguousarray(e), int(radius))
    scale = np.maximum(np.abs(e).mean(axis=0), 1e-12)
    w = np.exp(-(e - e.min(axis=0)) / (float(tau) * scale))
    return w / w.sum(axis=0)


def blend_candidates(outputs: np.ndarray, outputs_a: np.ndarray, outputs_b: np.ndarray, half_a: np.ndarray,
                     half_b: np.ndarray, config: SelectionConfig) -> np.ndarray:
    """(H, W, 3) float32: the K candidates blended by blend_weights of their cross half-buffer estimates.

    ``outputs``: (K, H, W, 3) each candidate's filter on the full buffers (candidate 0 the network's own θ, the
    estimates' reference); ``outputs_a`` / ``outputs_b``: (K, H, W, 3) the same on half buffer A / B alone;
    ``half_a`` / ``half_b``: (H, W, 3) the half buffers' colour means. One candidate: it, unchanged.
    """
    outputs = np.asarray(outputs)
    if outputs.ndim != 4 or outputs.shape[3] != 3 or np.shape(outputs_a) != outputs.shape \
            or np.shape(outputs_b) != outputs.shape:
        raise ValueError(f"candidates must be three (K, H, W, 3) stacks of one shape, got {outputs.shape}, "
                         f"{np.shape(outputs_a)} and {np.shape(outputs_b)}")
    if len(outputs) == 1:
        return np.asarray(outputs[0], np.float32)
    errors = np.stack([cross_half_error(outputs_a[k], outputs_b[k], half_a, half_b, outputs[0])
                       for k in range(len(outputs))])
    weights = blend_weights(errors, config.radius, config.tau)
    blended = np.zeros(outputs.shape[1:], np.float64)
    for k in range(len(outputs)):
        blended += weights[k][..., None] * outputs[k]
    return blended.astype(np.float32)
