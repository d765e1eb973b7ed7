"""sha256 (16 hex digits) of the default pipeline's outputs on seeded inputs: run it with two revisions' code
(e.g. ``PYTHONPATH=OLD python bench/default_hashes.py``, OLD from ``git archive REV lbf | tar -x -C OLD``)
to show that a change keeps the defaults bit-identical.

Hashed: prepare_inputs (colour, colour variance, features, their variances, secondary), fast.apply_filter
and remove_output_spikes of it, and the training filter's output and θ gradient (numba backend, float32)
on 300 random pixels, for the three variants at r = 9, on two synthetic scenes with seeded random θ.
"""
from __future__ import annotations

import hashlib

import numpy as np


def _h(*arrs: np.ndarray) -> str:
    m = hashlib.sha256()
    for a in arrs:
        m.update(np.ascontiguousarray(a).tobytes())
    return m.hexdigest()[:16]


def main() -> None:
    import torch

    from lbf.features import prepare_inputs
    from lbf.features.spikes import remove_output_spikes
    from lbf.filter.config import FilterConfig
    from lbf.filter.fast import apply_filter
    from lbf.filter.torch_filter import filter_pixels, image_tensors
    from lbf.synthetic import synthetic_buffers

    for hh, ww, spp, seed in [(70, 90, 8, 3), (131, 67, 4, 11)]:
        b = synthetic_buffers(hh, ww, spp, seed=seed)[0]
        fi = prepare_inputs(b)
        print("prepare", hh, ww, _h(fi.color, fi.color_var, fi.features, fi.feature_var, fi.secondary), flush=True)
        rng = np.random.default_rng(seed)
        for variant in ("bilateral", "bilateral_color", "nlm"):
            cfg = FilterConfig(radius=9, variant=variant)
            th = rng.uniform(0.001, 0.5, (hh, ww, cfg.num_theta)).astype(np.float32)
            th[..., 0] *= 0.05
            out = apply_filter(fi, th, cfg)
            print("fast", variant, _h(out), "spikes", _h(remove_output_spikes(out)), flush=True)
            img = image_tensors(fi, torch.float32)
            ys = torch.from_numpy(rng.integers(0, hh, 300))
            xs = torch.from_numpy(rng.integers(0, ww, 300))
            t = torch.from_numpy(th[ys.numpy(), xs.numpy()]).requires_grad_(True)
            o = filter_pixels(img, ys, xs, t, cfg)
            o.sum().backward()
            print("train", variant, _h(o.detach().numpy(), t.grad.numpy()), flush=True)


if __name__ == "__main__":
    main()
