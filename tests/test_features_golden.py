"""prepare_inputs against the outputs of the preprocessing before the issue-13 speed work (tests/data, written by
tests/make_prepare_golden.py at f6247da): the faster kernels must reproduce them within 1e-4 relative."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lbf.features import prepare_inputs

from make_prepare_golden import CASES, FIELDS, golden_buffers

GOLDEN = Path(__file__).parent / "data" / "prepare_inputs_golden.npz"


def _close(got: np.ndarray, want: np.ndarray, what: str) -> None:
    """|got - want| <= 1e-4 |want|, with |want| floored at 1e-3 of the channel's largest magnitude (values that
    are differences of nearly equal numbers, e.g. a normal component near 0, are compared at the channel's scale)."""
    assert got.shape == want.shape and got.dtype == want.dtype, what
    scale = np.maximum(np.abs(want), 1e-3 * np.abs(want).max(axis=(0, 1), keepdims=True))
    err = np.abs(got.astype(np.float64) - want) / np.maximum(scale, 1e-30)
    assert err.max() <= 1e-4, f"{what}: max relative difference {err.max():.3g}"


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}x{c[1]}")
def test_prepare_inputs_reproduces_the_reference_outputs(case):
    h, w, spp, seed = case
    golden = np.load(GOLDEN)
    fi = prepare_inputs(golden_buffers(h, w, spp, seed))
    for f in FIELDS:
        _close(getattr(fi, f), golden[f"{h}x{w}_{f}"], f"{h}x{w} {f}")


def test_the_comparison_can_fail():
    want = np.ones((2, 2, 1), np.float32)
    _close(want * (1 + 5e-5), want, "within")
    with pytest.raises(AssertionError):
        _close(want * (1 + 2e-4), want, "outside")
