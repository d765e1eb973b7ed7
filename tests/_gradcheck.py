"""A central-difference check of per-pixel filter gradients, shared by the filter-option tests."""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


def assert_central_differences(rows: Callable, theta, columns: Sequence[int], *, h: float = 1e-6,
                               rtol: float = 1e-5, atol: float = 1e-9):
    """``rows(theta)`` (N,) float64 tensor, row n a function of theta[n] only (one pixel's output, weighted and
    summed over channels). The autograd gradient of rows(theta).sum() in each of ``columns`` must equal the central
    difference (rows(θ + h e_k) − rows(θ − h e_k)) / 2h of every row. Returns the gradient (N, K)."""
    import torch

    t = theta.detach().clone().requires_grad_()
    rows(t).sum().backward()
    for k in columns:
        up, down = t.detach().clone(), t.detach().clone()
        up[:, k] += h
        down[:, k] -= h
        with torch.no_grad():
            fd = (rows(up) - rows(down)) / (2 * h)
        np.testing.assert_allclose(t.grad[:, k].numpy(), fd.numpy(), rtol=rtol, atol=atol)
    return t.grad
