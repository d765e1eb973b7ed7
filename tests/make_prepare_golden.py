"""Write tests/data/prepare_inputs_golden.npz: lbf.features.prepare_inputs outputs of seeded synthetic buffers.

The file holds the outputs of the preprocessing code as it was before the issue-13 speed work (commit
f6247da); tests/test_features_golden.py checks that today's code reproduces them within 1e-4 relative.
Re-run only to record a deliberate change of the method (then say so in the commit):

    .venv/bin/python tests/make_prepare_golden.py
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: (height, width, spp, seed): odd sizes, one below the 8-px MAD block, one with several NL-means tiles' worth of rows
CASES = ((41, 37, 8, 3), (7, 12, 4, 5), (70, 19, 8, 9))
FIELDS = ("color", "color_var", "features", "feature_var", "secondary")


def golden_buffers(h: int, w: int, spp: int, seed: int):
    """Synthetic buffers with a few fireflies in the colour (so both spike tests fire)."""
    from lbf import channels as ch
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(h, w, spp, seed=seed)
    c = bufs[ch.COLOR]
    rng = np.random.default_rng(seed + 100)
    for _ in range(3):
        y, x = int(rng.integers(h)), int(rng.integers(w))
        c.mean[y, x] *= 500.0
        c.var[y, x] *= 1e5
        c.half0[y, x] *= 800.0
    return bufs


def main() -> int:
    from lbf.features import prepare_inputs

    out = {}
    for h, w, spp, seed in CASES:
        fi = prepare_inputs(golden_buffers(h, w, spp, seed))
        for f in FIELDS:
            out[f"{h}x{w}_{f}"] = getattr(fi, f)
    path = Path(__file__).parent / "data" / "prepare_inputs_golden.npz"
    np.savez_compressed(path, **out)
    print(path, path.stat().st_size, "bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
