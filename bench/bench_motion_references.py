#!/usr/bin/env python3
"""Do two independent references of a motion scene agree within their noise? Old (4 instants) vs new time sampling.

Renders scene INDEX of a dataset's plan (its family and scene seed from the manifest's config) at --res,
two --spp references with sampler seeds 11 and 12, once with 4 shutter instants and once with the scene's
own time strata (one instant per REF_SPP_PER_INSTANT spp), and prints relMSE(A vs B), the noise floors and
the mean over pixels of (A - B)^2 / (var A + var B) (~1 when they differ by noise alone).

    nice -n 15 .venv/bin/python bench/bench_motion_references.py --data data/heldout --index 7 --res 64 --spp 1024
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset folder (its manifest's config gives the scene plan)")
    p.add_argument("--index", type=int, default=7, help="scene index (default 7: the motion scene of data/heldout)")
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--spp", type=int, default=1024)
    args = p.parse_args(argv)
    from lbf.datagen.datagen import _config_from_dict, scene_plan
    from lbf.datagen.mitsuba_setup import init_mitsuba

    init_mitsuba()
    from lbf.datagen import renderer
    from lbf.datagen.scenes import make_scene
    from lbf.metrics import relmse

    cfg = _config_from_dict(json.loads((Path(args.data) / "manifest.json").read_text())["config"])
    sid, family, seed = scene_plan(cfg, args.index)
    spec = make_scene(family, seed, args.res, args.res)
    scene = spec.load()
    set_time = spec.make_set_time(scene)
    print(f"{sid} ({family}, scene seed {seed}) at {args.res}^2, {args.spp} spp")
    for strata in (4, spec.time_strata):
        t0 = time.perf_counter()
        a, b = (renderer.render_reference(scene, args.spp, s, set_time=set_time, time_strata=strata, progress=False)
                for s in (11, 12))
        v = a.var + b.var
        chi = float(np.mean(np.where(v > 0, (a.mean - b.mean) ** 2 / np.maximum(v, 1e-30), 0.0)))

        def floor(r):
            return float(np.mean(r.var / (r.mean.astype(np.float64) ** 2 + 0.01)))

        print(f"instants {a.attributes['time_strata']}: relMSE(A vs B) {relmse(a.mean, b.mean):.5f}  floors "
              f"{floor(a):.5f} + {floor(b):.5f}  mean (A-B)^2/(varA+varB) {chi:.3f}  {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
