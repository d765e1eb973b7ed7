"""How well does each error estimate rank the true per-pixel error? (Spearman, per scene and spp)

For every scene of a dataset and spp level: the estimator's map and the true relative squared
error of its method's output against the reference (for ``threshold``: of the noisy input),
both box-smoothed 5x5 (what the allocation sees), and the raw maps. ``NAME@S`` runs method NAME's
estimate on S x S block-merged buffers (its ``estimate_scale``; e.g. ``lbf@4``).

    nice .venv/bin/python bench/bench_error_estimates.py data/test --spp 4 8
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--spp", type=int, nargs="*", default=[4, 8])
    ap.add_argument("--estimators", nargs="*", default=["threshold", "lbf", "sure"])
    args = ap.parse_args(argv)

    from lbf import exr
    from lbf.dataset import load_manifest
    from lbf.methods import create_method
    from lbf.metrics import relmse_map
    from lbf.sampling import ThresholdSampler, smooth_error, spearman

    print(f"load before: {os.getloadavg()}")
    man = load_manifest(args.dataset)
    methods = {}
    for n in args.estimators:
        base, _, scale = n.partition("@")
        methods[n] = ThresholdSampler() if base == "threshold" else create_method(base)
        if scale:
            methods[n].estimate_scale = int(scale)
    rows = []
    outputs = {}  # denoised output of each base method for the current buffers (a scale changes only the estimate)
    for scene in man.scenes:
        ref = exr.read_reference(scene.reference_path).mean
        for spp in args.spp:
            bufs = exr.read_buffers(scene.buffer_path(spp))
            row = {"scene": scene.id, "spp": spp}
            outputs.clear()
            for n, m in methods.items():
                base = n.partition("@")[0]
                if base not in outputs:
                    outputs[base] = bufs.color if base == "threshold" else m.denoise(bufs)
                out = outputs[base]
                true = relmse_map(out, ref)
                est = m.error_estimate(bufs)
                row[n] = round(spearman(smooth_error(est, 2), smooth_error(true, 2)), 3)
                row[f"{n}_raw"] = round(spearman(est, true), 3)
            rows.append(row)
            print(json.dumps(row), flush=True)
    for n in args.estimators:
        for spp in args.spp:
            v = [r[n] for r in rows if r["spp"] == spp]
            vr = [r[f"{n}_raw"] for r in rows if r["spp"] == spp]
            print(f"{n} @ {spp} spp: mean Spearman smoothed {np.mean(v):.2f} (min {np.min(v):.2f}), raw {np.mean(vr):.2f}")
    print(f"load after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
