"""One (scene, render seed) pair of the adaptive benchmark, taken apart: where adaptive-lbf wins or loses.

For a procedural family at a scene seed and size it renders uniform 8 spp and the default adaptive-lbf loop
(4 -> 8, one round; the same seeds as bench/bench_adaptive.py, so the same buffers), denoises both with LBF and
prints one JSON line:

- the ratios adaptive / uniform with LBF and OIDN (as in bench_adaptive.py);
- how well the LBF error estimate at 4 spp ranks the true per-pixel error of LBF's output at 4 spp (Spearman,
  per pixel and over b x b blocks), its mean against the true mean (the estimate sees variance, not bias), and
  the share of the error in the top 10 % of the pixels for both;
- an *oracle* allocation: the same loop with the true 4-spp error map in place of the estimate (clipped at
  0.9 and smoothed as the default; and with the ``sqrt`` rule, unclipped), i.e. what a perfect map of this
  render's error would have gained with the same allocation;
- by the final per-pixel count (4, 6-10, > 10 spp): the share of the pixels, uniform's error share and
  adaptive's error there over uniform's;
- the share of the total error in the worst 0.1 % / 1 % of the pixels, and the ratio without the worst 1 %.

--npz also saves the maps (estimate, true 4-spp error, both 8-spp error maps, counts, reference).

    python bench/adaptive_pair_diag.py soft_shadows --seed 2000 --size 256 --render-seed 99 --ref-cache refs
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _blocks(a: np.ndarray, f: int) -> np.ndarray:
    h, w = a.shape
    return a[:h // f * f, :w // f * f].reshape(h // f, f, w // f, f).mean((1, 3))


def _top_share(a: np.ndarray, q: float) -> float:
    s = np.sort(a.ravel())[::-1]
    return float(s[:max(1, int(q * s.size))].sum() / s.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("family")
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--render-seed", type=int, default=2007)
    ap.add_argument("--ref-spp", type=int, default=None, help="default 1024 at 128 px and below, else 512")
    ap.add_argument("--ref-cache", required=True, help="bench_adaptive.py's --ref-cache folder (must hold the reference)")
    ap.add_argument("--npz", default=None, help="also save the maps here")
    args = ap.parse_args(argv)
    ref_spp = args.ref_spp or (1024 if args.size <= 128 else 512)
    ref_file = Path(args.ref_cache) / f"{args.family}-{args.seed}_{args.size}_{ref_spp}_{args.seed + 1}.npy"
    if not ref_file.exists():
        print(f"adaptive_pair_diag: no reference {ref_file} (render it with bench_adaptive.py --ref-cache)")
        return 2
    ref = np.load(ref_file)

    from lbf.datagen.mitsuba_setup import init_mitsuba

    init_mitsuba()
    import mitsuba as mi

    import lbf.datagen.integrator  # noqa: F401
    from lbf import sampling
    from lbf.datagen.adaptive import ProgressiveRender
    from lbf.datagen.renderer import render_buffers
    from lbf.datagen.scenes import make_scene
    from lbf.methods import create_method
    from lbf.metrics import relmse, relmse_map

    spec = make_scene(args.family, args.seed, args.size, args.size)
    scene = mi.load_dict(spec.scene_dict)
    set_time, strata = spec.make_set_time(scene), spec.time_strata
    lbf, oidn = create_method("lbf"), create_method("oidn")
    budget, init = 8, 4

    def loop(weights_of, rule=sampling.PROPORTIONAL):
        """render_adaptive's loop (same seeds), with the weight map from ``weights_of(buffers at 4 spp)``."""
        p = ProgressiveRender(scene, args.render_seed, set_time=set_time, time_strata=strata, total_spp=budget)
        h, w = p.shape
        p.add(np.full((h, w), init, np.int64))
        b4 = p.buffers()
        new = sampling.schedule(budget, init, 1, h * w)[0]
        p.add(sampling.allocate(weights_of(b4), p.counts, new, max_spp=4 * budget, rule=rule))
        return b4, p.buffers()

    def err_map(bufs):
        return relmse_map(lbf.denoise(bufs), ref).astype(np.float64)

    uni = render_buffers(scene, budget, args.render_seed, set_time=set_time, time_strata=strata)
    e_u = err_map(uni)
    res = {"scene": f"{args.family}-{args.seed}@{args.render_seed}", "size": args.size,
           "uniform_lbf": float(e_u.mean()), "uniform_oidn": relmse(oidn.denoise(uni), ref)}
    held = {}

    def default_weights(b4):
        held["est"] = lbf.error_estimate(b4)
        return sampling.strategy_weights("lbf", b4, lbf)

    b4, ada = loop(default_weights)
    est, e4, e_a = held["est"], err_map(b4), err_map(ada)
    res["adaptive_lbf"] = float(e_a.mean()) / res["uniform_lbf"]
    res["adaptive_oidn"] = relmse(oidn.denoise(ada), ref) / res["uniform_oidn"]
    for f in (1, 4, 8, 16):
        res[f"spearman_b{f}"] = sampling.spearman(_blocks(est, f), _blocks(e4, f))
    res["estimate_mean_over_true"] = float(est.mean() / e4.mean())
    res["top10_share_estimate"], res["top10_share_true"] = _top_share(est, 0.1), _top_share(e4, 0.1)
    _, orc = loop(lambda b: sampling.smooth_error(sampling.clip_error(e4, 0.9), 2))
    res["oracle_lbf"] = float(err_map(orc).mean()) / res["uniform_lbf"]
    _, orc2 = loop(lambda b: sampling.smooth_error(sampling.clip_error(e4, None), 2), rule=sampling.SQRT)
    res["oracle_sqrt_lbf"] = float(err_map(orc2).mean()) / res["uniform_lbf"]
    n = ada.pixel_spp
    for name, m in (("at4", n <= 4), ("6-10", (n > 4) & (n <= 10)), (">10", n > 10)):
        res[f"pixels_{name}"] = float(m.mean())
        res[f"uniform_error_share_{name}"] = float(e_u[m].sum() / e_u.sum())
        res[f"adaptive_over_uniform_{name}"] = float(e_a[m].sum() / max(e_u[m].sum(), 1e-30))
    order = np.argsort(-(e_u + e_a).ravel())
    for q in (0.001, 0.01):
        k = order[:max(1, int(q * order.size))]
        res[f"worst{q * 100:g}%_share_uniform"] = float(e_u.ravel()[k].sum() / e_u.sum())
        res[f"worst{q * 100:g}%_share_adaptive"] = float(e_a.ravel()[k].sum() / e_u.sum())
    rest = order[int(0.01 * order.size):]
    res["ratio_without_worst1%"] = float(e_a.ravel()[rest].sum() / e_u.ravel()[rest].sum())
    if args.npz:
        np.savez_compressed(args.npz, estimate=est, true4=e4, error_uniform=e_u, error_adaptive=e_a, counts=n, ref=ref)
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
