"""Render a second, independent reference for every scene of an `lbf datagen` dataset.

The oracle-theta ceiling (lbf.train.oracle) fits theta to a reference; where that reference is still
noisy (glass and indirect at 2048 spp) the fit also follows the reference's noise. Scoring the fit
against an independent reference of the same scene (same scene seed, other sampler seed) removes that
optimism. Writes OUT/<scene_id>/reference.exr; never touches the dataset.

    nice .venv/bin/python bench/render_second_reference.py --data data/test --out OUT --spp 2048
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

#: Key mixed into the reference seed so it differs from datagen's (which uses item_seed(seed, "reference")).
SECOND_REFERENCE_KEY = 7


def main(argv: list[str] | None = None) -> int:
    from lbf import exr
    from lbf.dataset import load_manifest
    from lbf.datagen.datagen import _derive
    from lbf.datagen.mitsuba_setup import init_mitsuba
    from lbf.datagen.renderer import render_reference
    from lbf.datagen.scenes import make_scene
    from lbf.fsutil import atomic_path

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--spp", type=int, default=2048)
    p.add_argument("--scenes", nargs="*", default=None, help="scene ids (default: all)")
    args = p.parse_args(argv)
    init_mitsuba()
    man = load_manifest(args.data)
    max_depth = int(man.config.get("max_depth", 8))
    for s in man.scenes:
        if args.scenes and s.id not in args.scenes:
            continue
        dst = Path(args.out) / s.id / "reference.exr"
        if dst.exists():
            continue
        h, w = exr.read_image_size(s.reference_path)
        spec = make_scene(s.family, s.seed, w, h)
        scene = spec.load()
        t0 = time.perf_counter()
        ref = render_reference(scene, args.spp, _derive(s.seed, SECOND_REFERENCE_KEY, 0), max_depth=max_depth,
                               set_time=spec.make_set_time(scene), time_strata=spec.time_strata, progress=False)
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst, suffix=".exr") as tmp:
            exr.write_reference(tmp, ref)
        print(f"{s.id}: {args.spp} spp in {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
