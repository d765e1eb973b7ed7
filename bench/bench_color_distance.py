"""The bilateral colour term's distances (linear, compressed, ...) with the same θ: relMSE per scene and spp.

For every scene of a dataset and every noisy level: the fixed-θ ablation (cbf) and the LBF model (θ from
--model, trained with whatever distance its metadata names) filtered once with each colour distance, the rest
of the pipeline (preprocessing, post-filter spike removal) unchanged. Prints one line per (scene, spp) and the
geometric mean over scenes of each distance's relMSE over the first one's (--distances, default linear
compressed) per spp. Measures what the distance alone changes (no
retraining); docs/benchmarks.md, "the compressed colour distance".

Usage: python bench/bench_color_distance.py --data DATASET [--model M.onnx] [--spp 4 8 16 32] [--border 8]
       [--distances linear compressed compressed_local] [--methods cbf lbf]
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from lbf.dataset import load_manifest
from lbf.exr import read_buffers, read_reference
from lbf.filter.config import COLOR_DISTANCES
from lbf.features import prepare_inputs
from lbf.features.spikes import remove_output_spikes
from lbf.filter.fast import apply_filter
from lbf.inference.method import FixedThetaDenoiser, LBFDenoiser
from lbf.metrics import crop_border, relmse


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=Path, help="dataset folder made by 'lbf datagen'")
    p.add_argument("--model", default=None, help="ONNX model of the lbf rows (default: the shipped one)")
    p.add_argument("--spp", type=int, nargs="+", default=[4, 8, 16, 32])
    p.add_argument("--border", type=int, default=8, help="pixels cropped at each side before scoring")
    p.add_argument("--distances", nargs="+", default=["linear", "compressed"], choices=COLOR_DISTANCES,
                   help="colour distances to run; the geometric means are over the first one")
    p.add_argument("--methods", nargs="+", default=["cbf", "lbf"], choices=("cbf", "lbf"))
    args = p.parse_args(argv)
    DISTANCES = args.distances  # noqa: N806
    methods = {m: FixedThetaDenoiser() if m == "cbf" else LBFDenoiser(model=args.model) for m in args.methods}
    ratios: dict[tuple[str, str, int], list[float]] = {}
    manifest = load_manifest(args.data)
    print("scene spp " + " ".join(f"{m}-{d}" for m in methods for d in DISTANCES))
    for scene in manifest.scenes:
        ref = crop_border(read_reference(scene.reference_path).mean, args.border)
        for spp in args.spp:
            inputs = prepare_inputs(read_buffers(scene.buffer_path(spp)))
            row = []
            for name, method in methods.items():
                theta = method.theta_for(inputs)
                errs = [relmse(crop_border(remove_output_spikes(
                    apply_filter(inputs, theta, replace(method.config, color_distance=d))), args.border), ref)
                    for d in DISTANCES]
                for d, e in zip(DISTANCES[1:], errs[1:]):
                    ratios.setdefault((name, d, spp), []).append(e / errs[0])
                row += errs
            print(f"{scene.id} {spp} " + " ".join(f"{e:.5f}" for e in row), flush=True)
    for d in DISTANCES[1:]:
        for spp in args.spp:
            geo = {m: math.exp(np.mean(np.log(ratios[m, d, spp]))) for m in methods}
            print(f"geo-mean {d}/{DISTANCES[0]} at {spp} spp over {len(manifest.scenes)} scenes: "
                  + ", ".join(f"{m} {g:.3f}" for m, g in geo.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
