"""Per-pixel choice among scaled filter parameters, by the filter's own error estimate ('lbf-select').

The network predicts one θ per pixel; on scenes unlike its training data that θ smooths too much or too
little. Scaling every parameter of a pixel by s multiplies its whole exponent by s, so the weights become
w^s: s < 1 smooths more, s > 1 less. The method filters the image with each candidate scale and blends the
candidates per pixel by how small their error is expected to be. Two estimates of that error:

- "sure" (the default): Stein's unbiased risk estimate, as SURE-based reconstruction uses it (Li, Wu and
  Chuang 2012, "SURE-based Optimization for Adaptive Sampling and Reconstruction"):
  MSE ≈ (f - c)^2 - σ^2 + 2 σ^2 ∂f/∂c, with ∂f/∂c = 1/Σw, the pixel's own weight in its output, when the weights
  are held fixed (their dependence on the colour, through the colour term, is left out). It needs only the
  full-buffer filter and its weight sums.
- "cross": the cross half-buffer estimate of NFOR (Bitterli et al. 2016, "Nonlinearly Weighted First-order
  Regression for Denoising Monte Carlo Renderings"): the colour's two half buffers A and B hold independent
  samples, so the filter run on A alone, f_A, is independent of B's colour and
  E[(f_A - c_B)^2] = MSE(f_A) + Var(c_B); subtracting (f_A - f_B)^2 / 4 (half of f_A's variance) makes it an
  estimate for the full-sample filter. It needs the filter on each half buffer too (three passes, not one).

Both carry a term common to all candidates (the cross estimate's Var(c_B) = 2 σ^2; SURE gets the same added),
which the soft minimum's scale sees. The per-pixel estimates are noisy: each is box-averaged over a
(2r+1)^2 window before the candidates are weighted by exp(-(e_k - min e) / (tau * mean |e|)).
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


#: The error estimates ("sure" needs only the full-buffer filter; "cross" also the filter on each half buffer).
ESTIMATES: tuple[str, ...] = ("sure", "cross")


@dataclass(frozen=True)
class SelectionConfig:
    """How 'lbf-select' picks among scaled θ per pixel."""

    estimate: str = field(default="sure", metadata={
        "help": "error estimate: 'sure' (Stein's, from the full-buffer filter alone) or 'cross' (NFOR's cross "
                "half-buffer estimate, two more filter passes)", "choices": ESTIMATES})
    scales: tuple[float, ...] = field(default=DEFAULT_SCALES, metadata={
        "help": "candidate factors of the network's θ (1 = the network's own; < 1 smooths more)"})
    radius: int = field(default=DEFAULT_RADIUS, metadata={
        "help": "the error estimates are box-averaged over (2r+1)^2 pixels before the candidates are weighted"})
    tau: float = field(default=DEFAULT_TAU, metadata={
        "help": "soft-minimum temperature, relative to the mean |estimate| at the pixel (-> 0: the argmin)"})

    def __post_init__(self) -> None:
        if self.estimate not in ESTIMATES:
            raise ValueError(f"selection estimate {self.estimate!r}: choose from {', '.join(ESTIMATES)}")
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


def sure_error(output: np.ndarray, color: np.ndarray, color_var: np.ndarray, inverse_weight: np.ndarray,
               reference_output: np.ndarray) -> np.ndarray:
    """(H, W) float64 relative SURE of one candidate, plus the 2 σ² the cross estimate also carries.

    ``output``: (H, W, 3) the candidate's filtered image; ``color`` / ``color_var``: (H, W, 3) the colour mean
    it averaged and that mean's variance σ²; ``inverse_weight``: (H, W) 1/Σw of its filter (the derivative of a
    pixel's output by its own colour, weights held fixed); ``reference_output`` as in cross_half_error.
    Returns the mean over RGB of [(f - c)² - σ² + 2 σ²/Σw + 2 σ²] / (out² + 0.01), i.e. of
    [(f - c)² + σ² (1 + 2/Σw)] / (out² + 0.01).
    """
    f, c = np.asarray(output, np.float64), np.asarray(color, np.float64)
    v = np.asarray(color_var, np.float64)
    inv = np.asarray(inverse_weight, np.float64)[..., None]
    den = np.asarray(reference_output, np.float64) ** 2 + _EPS
    return (((f - c) ** 2 + v * (1.0 + 2.0 * inv)) / den).mean(axis=2)


def sure_errors(outputs: np.ndarray, color: np.ndarray, color_var: np.ndarray,
                inverse_weights: np.ndarray) -> np.ndarray:
    """(K, H, W) float32: sure_error of each of the K candidates ``outputs`` (K, H, W, 3) with its
    ``inverse_weights`` (K, H, W), relative to candidate 0's output, in one pass over the pixels (the same
    float64 arithmetic, rounded to float32). ``color`` / ``color_var`` (H, W, 3) as in sure_error."""
    from lbf._compile_helper import wait_for
    from lbf._parallel import run
    from lbf.filter._selector_kernels import sure_rows

    wait_for("selection")  # a cold cache's compile helper may be compiling these kernels
    outputs = np.ascontiguousarray(outputs)
    k, h, w = outputs.shape[:3]
    if outputs.shape[3:] != (3,) or np.shape(color) != (h, w, 3) or np.shape(color_var) != (h, w, 3) \
            or np.shape(inverse_weights) != (k, h, w):
        raise ValueError(f"candidates (K, H, W, 3) with colour and variance (H, W, 3) and inverse weights "
                         f"(K, H, W), got {outputs.shape}, {np.shape(color)}, {np.shape(color_var)} and "
                         f"{np.shape(inverse_weights)}")
    out = np.empty((k, h, w), np.float32)
    run(sure_rows, h, outputs, np.ascontiguousarray(color), np.ascontiguousarray(color_var),
        np.ascontiguousarray(inverse_weights), _EPS, out)
    return out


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


def blend_candidates(outputs: np.ndarray, errors: np.ndarray, config: SelectionConfig) -> np.ndarray:
    """(H, W, 3) float32: the K candidates ``outputs`` (K, H, W, 3) blended per pixel by blend_weights of their
    error estimates ``errors`` (K, H, W) (cross_half_error or sure_error). One candidate: it, unchanged."""
    outputs = np.asarray(outputs)
    if outputs.ndim != 4 or outputs.shape[3] != 3 or np.shape(errors) != outputs.shape[:3]:
        raise ValueError(f"candidates must be (K, H, W, 3) with errors (K, H, W), got {outputs.shape} and "
                         f"{np.shape(errors)}")
    if len(outputs) == 1:
        return np.asarray(outputs[0], np.float32)
    weights = blend_weights(errors, config.radius, config.tau)
    blended = np.zeros(outputs.shape[1:], np.float64)
    for k in range(len(outputs)):
        blended += weights[k][..., None] * outputs[k]
    return blended.astype(np.float32)
