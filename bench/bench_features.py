"""Speed of LBF preprocessing (lbf.features.prepare_inputs) against Intel OIDN on the same input in the same run.

Input: lbf.synthetic.synthetic_buffers(HEIGHT, WIDTH, 8), seed 0 (default 1280x720). numba kernels are
compiled (or loaded from the cache) and OIDN initialised on a 64x64 input first, not timed. Then:

- prepare_inputs, --repeats times: wall seconds (best and median) and process CPU seconds (all threads);
- one run split into its stages (stacking, robust variance, colour spikes, NL-means prefilter,
  secondary features, HWC output), wall and CPU seconds each;
- remove_output_spikes on the noisy colour (the post-filter step, same module);
- the peer: lbf.oidn.OIDNDenoiser().denoise on the same buffers, --repeats times, best wall seconds.

The ratio prepare_inputs / OIDN is the number to compare across machines and loads; CPU seconds
divided by the thread count estimate the wall time on an idle machine.

``--baseline DIR`` (DIR holding an older ``lbf`` package, e.g. ``git archive f6247da lbf | tar -x -C DIR``)
compares old and new code in the same run: the prepare_inputs and stage timings run in child processes,
alternating old (PYTHONPATH=DIR) and new (this tree) ``--rounds`` times, best of each; OIDN runs in this
process between the rounds. Both children use the same NUMBA_CACHE_DIR (the cache is keyed by source path).

Usage: nice python bench/bench_features.py [--size 1280x720] [--repeats 3] [--json out.json]
       nice python bench/bench_features.py --baseline /tmp/old --rounds 2 [--repeats 2]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def stages(buffers) -> dict[str, tuple[float, float]]:
    """prepare_inputs split into its steps: name -> (wall s, cpu s)."""
    import numpy as np

    from lbf import channels as ch
    from lbf import features as F
    from lbf.features.prefilter import nlm_prefilter_planar
    from lbf.features.secondary import secondary_planar
    from lbf.features.spikes import remove_color_spikes_planar
    from lbf.features.variance import robust_variance_planar

    t = {}
    (mean, v0, h0, h1), *t["stack"] = _timed(lambda: [F._stack_planar(buffers, s) for s in ch.STATS])
    var, *t["robust_variance"] = _timed(lambda: robust_variance_planar(v0, h0, h1))
    (color, color_var, _), *t["color_spikes"] = _timed(lambda: remove_color_spikes_planar(mean[:3], var[:3]))
    raw = np.ascontiguousarray(mean[3:])
    rv = np.ascontiguousarray(var[3:])
    (feats, fv), *t["nlm_prefilter"] = _timed(lambda: nlm_prefilter_planar(raw, rv, F._GSTART))
    sec, *t["secondary"] = _timed(lambda: secondary_planar(raw, feats, fv, buffers.spp, F._GSTART))
    _, *t["to_hwc"] = _timed(lambda: [F.to_hwc(a) for a in (color, color_var, feats, fv, sec)])
    return {k: tuple(v) for k, v in t.items()}

def _measure(width: int, height: int, repeats: int) -> dict:
    """prepare_inputs (best wall / its CPU of ``repeats``) and the stage split (best of ``repeats``), this lbf."""
    from lbf.features import prepare_inputs
    from lbf.synthetic import synthetic_buffers

    buffers, _ = synthetic_buffers(height, width, 8, seed=0)
    prepare_inputs(synthetic_buffers(64, 64, 8, seed=1)[0])
    runs = [_timed(lambda: prepare_inputs(buffers))[1:] for _ in range(repeats)]
    st: dict[str, list] = {}
    for _ in range(repeats):
        for k, v in stages(buffers).items():
            st.setdefault(k, []).append(v)
    import lbf

    return {"lbf": str(Path(lbf.__file__).parent), "prepare_inputs": min(runs),
            "stages": {k: min(v) for k, v in st.items()}}


def _compare(args, width: int, height: int) -> int:
    """Old (--baseline) and new code alternately in child processes, OIDN here; prints and writes a table."""
    here = Path(__file__).resolve()
    new_root = str(here.parent.parent)
    cmd = [sys.executable, str(here), "--child", "--size", f"{width}x{height}", "--repeats", str(args.repeats)]
    best: dict[str, dict] = {}
    oidn_s = []
    oidn = small = buffers = None
    if not args.no_oidn:
        from lbf.oidn import OIDNDenoiser
        from lbf.synthetic import synthetic_buffers

        buffers, _ = synthetic_buffers(height, width, 8, seed=0)
        small, _ = synthetic_buffers(64, 64, 8, seed=1)
        oidn = OIDNDenoiser()
        oidn.denoise(small)
    loads = [os.getloadavg()[0]]
    for _ in range(args.rounds):
        for name, root in (("old", str(Path(args.baseline).resolve())), ("new", new_root)):
            env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
            res = json.loads(out.strip().splitlines()[-1])
            if not res["lbf"].startswith(root):
                raise RuntimeError(f"the {name} child imported lbf from {res['lbf']}, not {root}")
            b = best.setdefault(name, {"prepare_inputs": res["prepare_inputs"], "stages": res["stages"]})
            if res["prepare_inputs"][0] < b["prepare_inputs"][0]:
                b["prepare_inputs"] = res["prepare_inputs"]
            for k, v in res["stages"].items():
                if v[1] < b["stages"][k][1]:  # best by CPU seconds (the less load-dependent number)
                    b["stages"][k] = v
            loads.append(os.getloadavg()[0])
        if oidn is not None:
            oidn_s.append(min(_timed(lambda: oidn.denoise(buffers))[1] for _ in range(args.repeats)))
            loads.append(os.getloadavg()[0])
    print(f"{width}x{height}, 8 spp; old = {args.baseline}, new = {new_root}; {args.rounds} rounds, "
          f"1-min load average {min(loads):.1f}-{max(loads):.1f}")
    print(f"{'':24s} {'old wall':>9s} {'old CPU':>8s} {'new wall':>9s} {'new CPU':>8s} {'CPU old/new':>11s}")
    rows = [("prepare_inputs", best["old"]["prepare_inputs"], best["new"]["prepare_inputs"])]
    rows += [(k, best["old"]["stages"][k], best["new"]["stages"][k]) for k in best["new"]["stages"]]
    for k, o, n in rows:
        print(f"{k:24s} {o[0]:9.3f} {o[1]:8.3f} {n[0]:9.3f} {n[1]:8.3f} {o[1] / n[1]:11.2f}")
    res = {"size": [width, height], "rounds": args.rounds, "repeats": args.repeats, "load": [min(loads), max(loads)],
           "old": best["old"], "new": best["new"]}
    if oidn_s:
        res["oidn_best_s"] = min(oidn_s)
        for name in ("old", "new"):
            res[f"ratio_{name}_to_oidn"] = best[name]["prepare_inputs"][0] / min(oidn_s)
        print(f"OIDN in process (peer), best: {min(oidn_s):.3f} s; prepare_inputs / OIDN: old "
              f"{res['ratio_old_to_oidn']:.2f}, new {res['ratio_new_to_oidn']:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT of the synthetic 8-spp input (default 1280x720)")
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions of each measurement (default 3)")
    p.add_argument("--no-oidn", action="store_true", help="skip the OIDN peer")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--baseline", help="directory with an older lbf package: compare old and new in this run")
    p.add_argument("--rounds", type=int, default=2, help="old/new alternations with --baseline (default 2)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size must be WIDTHxHEIGHT, got {args.size!r}", file=sys.stderr)
        return 2
    if args.repeats < 1:
        print("error: --repeats must be >= 1", file=sys.stderr)
        return 2

    if args.baseline:
        return _compare(args, width, height)
    if args.child:
        res = _measure(width, height, args.repeats)
        print(json.dumps(res))
        return 0

    import numba

    from lbf.features import prepare_inputs
    from lbf.features.spikes import remove_output_spikes
    from lbf.synthetic import synthetic_buffers

    buffers, _ = synthetic_buffers(height, width, 8, seed=0)
    small, _ = synthetic_buffers(64, 64, 8, seed=1)
    _, wall0, _ = _timed(lambda: prepare_inputs(small))  # compile or load the numba cache
    remove_output_spikes(small.color)
    res: dict = {"size": [width, height], "spp": 8, "threads": numba.get_num_threads(),
                 "warmup_s": wall0, "repeats": args.repeats}

    walls, cpus = [], []
    for _ in range(args.repeats):
        _, w, c = _timed(lambda: prepare_inputs(buffers))
        walls.append(w)
        cpus.append(c)
    res["prepare_inputs"] = {"best_s": min(walls), "median_s": statistics.median(walls),
                             "cpu_s": min(cpus), "wall_all": walls}
    res["stages"] = stages(buffers)
    sp = [_timed(lambda: remove_output_spikes(buffers.color))[1] for _ in range(args.repeats)]
    res["remove_output_spikes_s"] = min(sp)

    if not args.no_oidn:
        from lbf.oidn import OIDNDenoiser

        oidn = OIDNDenoiser()
        oidn.denoise(small)
        ow = [_timed(lambda: oidn.denoise(buffers))[1] for _ in range(args.repeats)]
        res["oidn_best_s"] = min(ow)
        res["ratio_prepare_to_oidn"] = min(walls) / min(ow)

    print(f"{width}x{height}, 8 spp, {res['threads']} numba threads, warm-up (64x64) {wall0:.1f} s")
    pi = res["prepare_inputs"]
    print(f"prepare_inputs: best {pi['best_s']:.2f} s, median {pi['median_s']:.2f} s wall; {pi['cpu_s']:.2f} s CPU")
    for k, (w, c) in res["stages"].items():
        print(f"  {k:16s} {w:6.2f} s wall {c:6.2f} s CPU")
    print(f"remove_output_spikes: {res['remove_output_spikes_s']:.3f} s")
    if "oidn_best_s" in res:
        print(f"OIDN (peer): {res['oidn_best_s']:.2f} s; prepare_inputs / OIDN = {res['ratio_prepare_to_oidn']:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
