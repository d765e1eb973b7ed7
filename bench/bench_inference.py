"""The whole LBF inference path on a 1280×720 input, against Intel OIDN on the same input in the same run.

Stages timed (seconds, best of --repeats): lbf.features.prepare_inputs, the network (LBFNet, torch
no_grad, untrained: its output initialisation gives the LBF paper's typical θ), the 55×55 fast filter
(lbf.filter.fast.apply_filter) and post-filter spike removal (lbf.features.spikes.remove_output_spikes);
then OIDN (lbf.oidn.OIDNDenoiser: pyoidn.denoise(colour, albedo, normal, hdr=True, quality="high")).
Input: lbf.synthetic.synthetic_buffers(720, 1280, 8). numba kernels are compiled (or loaded from the
cache) and OIDN initialised on a 64×64 input first, not timed. Peak memory: resident set size sampled
every 2 ms (/proc/self/statm) during the timed LBF run, and the part added above the loaded input.

``--shipped lbf lbf-select`` also times those methods whole with the shipped model (and its selector):
``create_method(name, tile=0).denoise(buffers)`` in the same process, best of --repeats, with the ratio to
the OIDN call.

Usage: nice python bench/bench_inference.py [--size 1280x720] [--variant bilateral|nlm] [--repeats 1]
                                            [--shipped lbf lbf-select]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _memory import PeakRSS  # noqa: E402


def lbf_stages(buffers, net, config, torch) -> tuple[np.ndarray, dict[str, float]]:
    """Run the inference path once; returns the image and per-stage seconds."""
    from lbf.features import prepare_inputs
    from lbf.features.spikes import remove_output_spikes
    from lbf.filter.fast import apply_filter

    t = {}
    s = time.perf_counter()
    inputs = prepare_inputs(buffers)
    t["prepare_inputs"] = time.perf_counter() - s
    s = time.perf_counter()
    with torch.no_grad():
        sec = torch.from_numpy(inputs.secondary.reshape(-1, inputs.secondary.shape[-1]))
        theta = net(sec).numpy().reshape(inputs.height, inputs.width, -1).astype(np.float32)
    t["network"] = time.perf_counter() - s
    s = time.perf_counter()
    filtered = apply_filter(inputs, theta, config)
    t["filter"] = time.perf_counter() - s
    s = time.perf_counter()
    out = remove_output_spikes(filtered)
    t["spikes"] = time.perf_counter() - s
    t["total"] = sum(t.values())
    return out, t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT of the synthetic 8-spp input (default 1280x720)")
    p.add_argument("--variant", default="bilateral", choices=["bilateral", "nlm"], help="filter variant")
    p.add_argument("--radius", type=int, default=27, help="filter radius (default 27: 55x55)")
    p.add_argument("--repeats", type=int, default=1, help="timed repetitions, best reported (default 1)")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--shipped", nargs="*", default=[], choices=["lbf", "lbf-select"],
                   help="also time these methods whole with the shipped model (lbf-select: lbf denoise's default)")
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size must be WIDTHxHEIGHT, got {args.size!r}", file=sys.stderr)
        return 2

    import torch

    from lbf import metrics
    from lbf.filter.config import FilterConfig
    from lbf.model import LBFNet
    from lbf.oidn import OIDNDenoiser
    from lbf.synthetic import synthetic_buffers

    config = FilterConfig(radius=args.radius, variant=args.variant)
    buffers, ref = synthetic_buffers(height, width, 8, seed=0)
    small, _ = synthetic_buffers(64, 64, 8, seed=1)
    torch.manual_seed(0)
    net = LBFNet(n_outputs=config.num_theta)
    oidn = OIDNDenoiser()
    s = time.perf_counter()
    lbf_stages(small, net, config, torch)   # numba compile / cache load
    oidn.denoise(small)                     # OIDN device + filter initialisation
    warm = time.perf_counter() - s

    best: dict[str, float] = {}
    with PeakRSS() as mem:
        for _ in range(args.repeats):
            out, t = lbf_stages(buffers, net, config, torch)
            if not best or t["total"] < best["total"]:
                best = t
    oidn_times = []
    for _ in range(args.repeats):
        s = time.perf_counter()
        oidn_out = oidn.denoise(buffers)
        oidn_times.append(time.perf_counter() - s)
    oidn_s = min(oidn_times)
    from lbf.methods import create_method

    shipped: dict[str, float] = {}
    for name in args.shipped:
        method = create_method(name, tile=0)
        method.denoise(small)  # its own kernels (the five-scale filter, the selector's box means) loaded first
        times = []
        for _ in range(args.repeats):
            s = time.perf_counter()
            method.denoise(buffers)
            times.append(time.perf_counter() - s)
        shipped[name] = min(times)
    res = {"size": f"{width}x{height}", "spp": 8, "variant": config.variant, "radius": config.radius,
           "threads": int(os.environ.get("NUMBA_NUM_THREADS", os.cpu_count() or 1)),
           "stages_s": {k: round(v, 3) for k, v in best.items()}, "oidn_s": round(oidn_s, 3),
           "ratio_total_to_oidn": round(best["total"] / oidn_s, 2),
           "peak_rss_mb": round(mem.peak / 2**20, 1), "rss_added_mb": round((mem.peak - mem.base) / 2**20, 1),
           "warmup_s": round(warm, 1),
           "relmse_lbf_untrained": round(float(metrics.relmse(out, ref.mean)), 5),
           "relmse_oidn": round(float(metrics.relmse(oidn_out, ref.mean)), 5),
           "relmse_noisy": round(float(metrics.relmse(buffers.color, ref.mean)), 5)}
    for name, seconds in shipped.items():
        res[f"shipped_{name}_s"] = round(seconds, 3)
        res[f"ratio_shipped_{name}_to_oidn"] = round(seconds / oidn_s, 2)
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
