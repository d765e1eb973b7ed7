"""lbf._parallel: serial kernels over work-item ranges on threads; results independent of the thread count."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from lbf import _parallel


def test_chunks_cover_the_range_in_order():
    assert _parallel.chunks(10, 3) == [(0, 3), (3, 6), (6, 10)]
    assert _parallel.chunks(2, 8) == [(0, 1), (1, 2)]  # never an empty chunk
    assert _parallel.chunks(0, 4) == []


def test_run_calls_every_item_once_on_several_threads():
    seen, names = [], set()

    def kernel(start, stop, out):
        names.add(threading.current_thread().name)
        for i in range(start, stop):
            out[i] += 1
            seen.append(i)

    out = np.zeros(37, np.int64)
    _parallel.run(kernel, 37, out, threads=3)
    assert sorted(seen) == list(range(37)) and (out == 1).all()
    assert len(names) >= 1
    calls = []
    _parallel.run(lambda s, e: calls.append((s, e)), 37, threads=1)
    assert calls == [(0, 37)]  # one thread: a single direct call
    _parallel.run(lambda s, e: calls.append((s, e)), 0, threads=4)
    assert calls == [(0, 37)]  # no items: no call


def test_run_raises_a_kernels_error():
    def kernel(start, stop):
        if start <= 5 < stop:
            raise ValueError("item 5")

    with pytest.raises(ValueError, match="item 5"):
        _parallel.run(kernel, 20, threads=2)


def test_set_num_threads():
    try:
        _parallel.set_num_threads(3)
        assert _parallel.num_threads() == 3
        with pytest.raises(ValueError):
            _parallel.set_num_threads(0)
    finally:
        _parallel.set_num_threads(None)
    assert _parallel.num_threads() >= 1


def test_preprocessing_and_filter_do_not_depend_on_the_thread_count():
    """One and two threads (and so any chunking) give bit-identical preprocessing, filter and spike removal."""
    from lbf.features import prepare_inputs
    from lbf.features.spikes import remove_output_spikes
    from lbf.filter.config import FilterConfig
    from lbf.filter.fast import apply_filter
    from lbf.synthetic import synthetic_buffers

    buffers, _ = synthetic_buffers(37, 45, spp=4, seed=2)
    cfg = FilterConfig(variant="nlm")
    theta = (0.05 + np.random.default_rng(0).random((37, 45, cfg.num_theta))).astype(np.float32)
    results = []
    try:
        for n in (1, 2):
            _parallel.set_num_threads(n)
            fi = prepare_inputs(buffers)
            out = apply_filter(fi, theta, cfg, tile=(4, 16))
            results.append((fi.color, fi.color_var, fi.features, fi.feature_var, fi.secondary, out,
                            remove_output_spikes(out)))
    finally:
        _parallel.set_num_threads(None)
    for one, two in zip(*results):
        np.testing.assert_array_equal(one, two)


def test_nested_run_inside_a_pool_thread_does_not_deadlock():
    out = np.zeros((6, 5), np.int64)

    def inner(start, stop, row):
        row[start:stop] += 1

    def outer(start, stop):
        for i in range(start, stop):
            _parallel.run(inner, 5, out[i], threads=2)

    _parallel.run(outer, 6, threads=2)
    assert (out == 1).all()
