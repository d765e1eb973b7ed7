"""Does a method's relMSE rise with spp? lbf / cbf with and without variance-spike removal, OIDN, noisy.

Each FOLDER holds spp0004.exr ... spp0064.exr (one render seed) and reference.exr (`lbf render`
output). Prints per folder and spp the relMSE (eps 0.01, 8-px border) of every row, then the mean
over folders and how many spp steps rise. "-novs" rows switch the variance-spike test of
lbf.features.prepare_inputs off (the pipeline before issue 12's fix).

    nice .venv/bin/python bench/bench_rising_error.py out/spheres_s0 out/spheres_s1 ...
"""
from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def variance_spikes_off():
    """prepare_inputs without its variance-spike step (lbf.features.variance_spike_mask gives no mask)."""
    import lbf.features as feats

    saved = feats.variance_spike_mask
    feats.variance_spike_mask = lambda raw_var, out=None: None
    try:
        yield
    finally:
        feats.variance_spike_mask = saved


def main(argv: list[str] | None = None) -> int:
    from lbf import exr, metrics
    from lbf.methods import create_method

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--spp", nargs="+", type=int, default=[4, 8, 16, 32, 64])
    p.add_argument("--border", type=int, default=8)
    args = p.parse_args(argv)
    methods = {m: create_method(m) for m in ("noisy", "cbf", "lbf", "oidn")}
    rows = ("noisy", "cbf-novs", "cbf", "lbf-novs", "lbf", "oidn")
    table: dict[str, dict[str, list[float]]] = {r: {} for r in rows}
    for folder in args.folders:
        ref = metrics.crop_border(exr.read_reference(folder / "reference.exr").mean, args.border)
        for spp in args.spp:
            b = exr.read_buffers(folder / f"spp{spp:04d}.exr")
            vals = {}
            for r in rows:
                name = r.split("-")[0]
                ctx = variance_spikes_off() if r.endswith("-novs") else contextlib.nullcontext()
                with ctx:
                    out = methods[name].denoise(b)
                vals[r] = metrics.relmse(metrics.crop_border(out, args.border), ref)
                table[r].setdefault(str(folder), []).append(vals[r])
            print(f"{folder.name} {spp:3d} spp  " + "  ".join(f"{r} {v:.4f}" for r, v in vals.items()), flush=True)
    print(f"\nmean over {len(args.folders)} folders (spp {' '.join(map(str, args.spp))}) and rising steps / total:")
    print("| row | " + " | ".join(f"{s} spp" for s in args.spp) + " | rising steps |")
    print("|---" * (len(args.spp) + 2) + "|")
    for r in rows:
        per = np.array(list(table[r].values()))  # (folders, spp)
        rises = int((np.diff(per, axis=1) > 0).sum())
        print(f"| {r} | " + " | ".join(f"{v:.4f}" for v in per.mean(0)) + f" | {rises}/{per.shape[0] * (per.shape[1] - 1)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
