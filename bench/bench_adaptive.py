"""Adaptive sampling at equal budget: uniform vs threshold vs adaptive-lbf vs adaptive-sure.

Renders procedural scenes (lbf.datagen.scenes families at a seed not used for training or the
test set) plus bench/scenes/spheres.xml, references at --ref-spp, and for each budget
(initial:mean, e.g. 4:8) the buffers of every strategy; each is denoised by every
--denoisers method and scored by relMSE against the reference. Prints per-scene rows and
geometric means of (strategy / uniform) per denoiser, the render and estimate seconds
(equal-time view) and, with --overhead-size, the loop overhead (estimates / render time).
A strategy ``NAME@S`` runs method NAME's error estimate with ``estimate_scale`` S (``lbf@1``: at
full resolution; plain ``lbf`` uses the method's default, lbf.sampling.auto_estimate_scale).

    nice .venv/bin/python bench/bench_adaptive.py --out out/bench_adaptive.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _scenes(args):
    """(name, mi.Scene, set_time, time_strata) of every benchmark scene."""
    import mitsuba as mi

    from lbf.datagen.scenes import make_scene

    out = []
    for fam in args.families:
        spec = make_scene(fam, args.seed, args.size, args.size)
        scene = mi.load_dict(spec.scene_dict)
        out.append((f"{fam}-{args.seed}", scene, spec.make_set_time(scene), spec.time_strata))
    for xml in args.xml:
        from lbf.datagen.render_cli import RenderConfig, load_scene

        scene, _ = load_scene(Path(xml), RenderConfig(out="x.exr", res=(args.size, args.size)))
        out.append((Path(xml).stem, scene, None, 1))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", nargs="*", default=["dof", "soft_shadows", "glossy", "glass", "textured",
                                                      "envmap", "indirect", "motion"])
    ap.add_argument("--xml", nargs="*", default=[str(HERE / "scenes" / "spheres.xml")])
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--render-seed", type=int, nargs="*", default=None,
                    help="seed(s) of the noisy renders (default seed + 7); several share one reference per scene")
    ap.add_argument("--ref-cache", default=None,
                    help="folder keeping the references (scene, size, ref spp, seed) for later runs")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--ref-spp", type=int, default=1024)
    ap.add_argument("--budgets", nargs="*", default=["4:8", "4:16", "8:32"])
    ap.add_argument("--strategies", nargs="*", default=["uniform", "threshold", "lbf", "sure"])
    ap.add_argument("--denoisers", nargs="*", default=["lbf", "sure", "oidn"])
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--model", default=None,
                    help="LBF model file of the lbf denoiser and of the lbf error estimate (default: the shipped one)")
    ap.add_argument("--overhead-size", type=int, default=0, help="also time the loop at this size (e.g. 256)")
    ap.add_argument("--out", default=None, help="JSON results file")
    ap.add_argument("--combine", nargs="*", default=None,
                    help="only summarise these JSON results files together (each (scene, render seed) one sample)")
    args = ap.parse_args(argv)
    if args.combine:
        rows = [r for f in args.combine for r in json.loads(Path(f).read_text())["rows"]]
        for r in rows:
            r["scene"] = f"{r['scene']}@{r.get('render_seed', 'default')}"
        print(json.dumps(summarize(rows, args), indent=1))
        print(per_scene_table(rows, args))
        return 0
    rseeds = [args.seed + 7] if not args.render_seed else [int(v) for v in args.render_seed]

    from lbf.datagen.mitsuba_setup import init_mitsuba

    init_mitsuba()
    import lbf.datagen.integrator  # noqa: F401
    from lbf.datagen.adaptive import render_adaptive
    from lbf.datagen.renderer import render_buffers, render_reference
    from lbf.methods import create_method
    from lbf.metrics import relmse

    def opts(name: str) -> dict:
        return {"model": args.model} if name == "lbf" and args.model else {}

    dens = {n: create_method(n, **opts(n)) for n in args.denoisers}
    estimators = {}
    for n in args.strategies:
        base, _, scale = _variant(n)[0].partition("@")
        if base in ("uniform", "threshold"):
            continue
        estimators[n] = create_method(base, **opts(base)) if scale or base not in dens else dens[base]
        if scale:
            estimators[n].estimate_scale = int(scale)
    rows = []
    print(f"load before: {os.getloadavg()}; lbf model: {args.model or 'shipped'}", flush=True)
    for name, scene, set_time, strata in _scenes(args):
        t0 = time.perf_counter()
        ref = _reference(args, name, lambda: render_reference(scene, args.ref_spp, args.seed + 1, set_time=set_time,
                                                               time_strata=strata, progress=False).mean)
        print(f"{name}: reference {time.perf_counter() - t0:.1f} s", flush=True)
        for rseed, b in [(r, b) for r in rseeds for b in args.budgets]:
            init, budget = (int(v) for v in b.split(":"))
            for strat in args.strategies:
                t0 = time.perf_counter()
                if strat == "uniform":
                    bufs = render_buffers(scene, budget, rseed, set_time=set_time, time_strata=strata)
                    t_render, t_est = time.perf_counter() - t0, 0.0
                else:
                    sname, opts = _variant(strat)
                    res = render_adaptive(scene, budget, rseed, strategy=sname.partition("@")[0], initial_spp=init,
                                          **{"iterations": args.iterations, **opts}, set_time=set_time,
                                          time_strata=strata, method=estimators.get(strat))
                    bufs, t_render, t_est = res.buffers, res.render_seconds, res.estimate_seconds
                row = {"scene": name, "render_seed": rseed, "initial": init, "budget": budget, "strategy": strat,
                       "render_s": t_render, "estimate_s": t_est,
                       "max_spp": float(bufs.pixel_spp.max()), "frac_at_initial": float((bufs.pixel_spp <= init).mean())}
                if args.model:
                    row["model"] = str(args.model)
                for dn, d in dens.items():
                    t1 = time.perf_counter()
                    out = d.denoise(bufs)
                    row[f"{dn}_s"] = time.perf_counter() - t1
                    row[dn] = relmse(out, ref)
                    row[f"{dn}_trim"] = trimmed_relmse(out, ref)
                rows.append(row)
                print(json.dumps(row), flush=True)
        if args.out:  # after every scene, so an interrupted run keeps what it measured
            _write_json(args.out, {"rows": rows, "partial": True})
    summary = summarize(rows, args)
    overhead = measure_overhead(args, estimators) if args.overhead_size else None
    print(json.dumps(summary, indent=1))
    if overhead:
        print(json.dumps(overhead, indent=1))
    if args.out:
        _write_json(args.out, {"rows": rows, "summary": summary, "overhead": overhead, "model": args.model,
                               "load_after": os.getloadavg()})
    print(f"load after: {os.getloadavg()}")
    return 0


def _variant(strat: str) -> tuple[str, dict]:
    """``lbf~r4~i2~q90`` -> ("lbf", {smoothing radius 4, 2 iterations, clip quantile 0.9}); ``~q100``: no clip;
    ``~sqrt``: the allocation rule ``sqrt`` (lbf.sampling.allocate).

    A plain name has no options (the defaults of render_adaptive).
    """
    name, *opts = strat.split("~")
    keys = {"r": "smooth_radius", "i": "iterations", "q": "clip_quantile"}
    out = {}
    for o in opts:
        if o == "sqrt":  # lbf.sampling.allocate's rule "sqrt"
            out["allocation"] = "sqrt"
        else:
            out[keys[o[0]]] = int(o[1:]) / 100.0 if o[0] == "q" else int(o[1:])
    return name, out


def _write_json(path, obj) -> None:
    """Write ``obj`` as JSON through a temporary file and a rename."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, p)


def _reference(args, name, render):
    """The scene's reference colour, from ``--ref-cache`` when it is there (another run may be rendering it)."""
    if not args.ref_cache:
        return render()
    d = Path(args.ref_cache)
    d.mkdir(parents=True, exist_ok=True)
    f = d / f"{name}_{args.size}_{args.ref_spp}_{args.seed + 1}.npy"
    lock = f.with_suffix(".lock")
    while not f.exists() and lock.exists():  # a concurrent run is rendering it
        time.sleep(5)
    if f.exists():
        return np.load(f)
    lock.touch()
    try:
        ref = render()
        tmp = f.with_name(f.stem + ".tmp.npy")
        np.save(tmp, ref)
        os.replace(tmp, f)
    finally:
        lock.unlink(missing_ok=True)
    return ref


#: Share of the pixels ``trimmed_relmse`` leaves out (the largest per-pixel errors).
TRIM_FRACTION = 0.001


def trimmed_relmse(estimate, reference, fraction: float = TRIM_FRACTION) -> float:
    """relMSE without the ``fraction`` of pixels with the largest per-pixel relMSE (fireflies).

    A diagnostic beside relMSE: at 8 spp one pixel's firefly can hold half of an image's relMSE.
    """
    from lbf.metrics import relmse_map

    e = np.sort(relmse_map(estimate, reference).astype(np.float64).ravel())
    keep = e.size - int(fraction * e.size)
    return float(e[:keep].mean())


def summarize(rows, args) -> dict:
    """Geometric mean over scenes of relMSE(strategy + denoiser) / relMSE(uniform + same denoiser).

    Also for ``DENOISER_trim`` (``trimmed_relmse``) where the rows have it.
    """
    out = {}
    for b in args.budgets:
        init, budget = (int(v) for v in b.split(":"))
        sel = [r for r in rows if r["budget"] == budget and r["initial"] == init]
        key = lambda r: (r["scene"], r.get("render_seed"))  # noqa: E731
        uni = {key(r): r for r in sel if r["strategy"] == "uniform"}
        for strat in args.strategies:
            for dn in list(args.denoisers) + [f"{d}_trim" for d in args.denoisers]:
                ratios = [r[dn] / uni[key(r)][dn] for r in sel if r["strategy"] == strat and key(r) in uni
                          and dn in r and dn in uni[key(r)]]
                if ratios:
                    k = f"{init}->{budget} {strat}+{dn} / uniform+{dn}"
                    out[k] = math.exp(float(np.mean(np.log(ratios))))
                    out[k + " (median, wins/pairs)"] = [float(np.median(ratios)), int(sum(q < 1 for q in ratios)),
                                                        len(ratios)]
            ratios = [r["lbf"] / uni[key(r)]["oidn"] for r in sel if r["strategy"] == strat
                      and "lbf" in r and "oidn" in r and key(r) in uni]
            if ratios:
                out[f"{init}->{budget} {strat}+lbf / uniform+oidn"] = math.exp(float(np.mean(np.log(ratios))))
    return out


def per_scene_table(rows, args, budget: int = 8, initial: int = 4) -> str:
    """Markdown table: per scene, each strategy's relMSE with each denoiser at one budget."""
    sel = [r for r in rows if r["budget"] == budget and r["initial"] == initial]
    cols = [(s, d) for d in args.denoisers for s in args.strategies]
    lines = ["| scene | " + " | ".join(f"{s}+{d}" for s, d in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for scene, seed in dict.fromkeys((r["scene"], r.get("render_seed")) for r in sel):
        by = {r["strategy"]: r for r in sel if r["scene"] == scene and r.get("render_seed") == seed}
        label = scene if "@" in scene else f"{scene}@{seed}"
        lines.append(f"| {label} | " + " | ".join(f"{by[s][d]:.4g}" if s in by else "–" for s, d in cols) + " |")
    return "\n".join(lines)


def measure_overhead(args, estimators, repeats: int = 3) -> dict:
    """Estimate time / render time of the loop (4 -> 8, the given iterations) on one scene at overhead_size².

    Each strategy runs ``repeats`` times (render seeds 3, 4, ...); the median ratio is reported beside
    every run. ``uniform`` is the loop's own bookkeeping (current buffers + allocation, no estimate).
    """
    import mitsuba as mi

    from lbf.datagen.adaptive import render_adaptive
    from lbf.datagen.scenes import make_scene

    spec = make_scene("soft_shadows", args.seed, args.overhead_size, args.overhead_size)
    scene = mi.load_dict(spec.scene_dict)
    out = {"size": args.overhead_size, "load_before": os.getloadavg()}
    render_adaptive(scene, 8, 1, strategy="uniform", initial_spp=4, iterations=1)  # warm-up (JIT)
    warm = render_adaptive(scene, 8, 2, strategy="uniform", initial_spp=4, iterations=1).buffers
    for strat, m in [("uniform", None)] + list(estimators.items()):
        if m is not None:
            m.error_estimate(warm)  # warm-up of the estimate's kernels
        runs = []
        for k in range(repeats):
            sname, opts = _variant(strat)
            res = render_adaptive(scene, 8, 3 + k, strategy=sname.partition("@")[0], initial_spp=4,
                                  **{"iterations": args.iterations, **opts}, method=m)
            runs.append({"render_s": res.render_seconds, "estimate_s": res.estimate_seconds,
                         "overhead": res.estimate_seconds / res.render_seconds})
        out[strat] = {"median_overhead": float(np.median([r["overhead"] for r in runs])), "runs": runs}
        print(strat, json.dumps(out[strat]), flush=True)
    out["load_after"] = os.getloadavg()
    return out


if __name__ == "__main__":
    raise SystemExit(main())
