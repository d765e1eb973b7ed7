"""Speed and memory of the LBF filter: the torch training filter and the numba inference filter.

Each measurement runs in its own child process (clean peak-RSS), on FilterInputs prepared from the
synthetic scene (lbf.synthetic + lbf.features.prepare_inputs), r = 27 unless --radius:

- ``torch``: filter_pixels forward + backward (float32, each of --backends) on a batch of --batch random
  pixels, ms per batch (best of --repeats), and the peak RSS added by forward+backward; for "nlm" also
  the distance precomputation alone and a step with it precomputed;
- ``fast`` : lbf.filter.fast.apply_filter on the whole image: wall and CPU seconds, pairs per second
  and per CPU-second, cycles per pair (--ghz) and the fraction of the float32 FMA peak (OPS_PER_PAIR
  operations per pair against --peak-lanes per core); with --ab also the previous kernels
  (bench/_fast_reference_<ref>.py, --ref 2dad96d by default, or ff93657) alternating with the
  new ones in the same child, and their ratio; unless
  --no-torch, the peer torch filter_pixels (no grad) over the same pixels in the same child;
- ``train``: the training filter at the training loop's real batch shape (lbf.train defaults: --images-per-batch
  images of --train-size, --batch-pixels / images random pixels each, one filter_pixels_batch call for them (the
  previous kernels: one filter_pixels call per image, as the loop made them before), the losses summed, one
  backward), numba backend, float32: forward + backward per step in ms and pixels per
  second; then whole optimiser steps (lbf.train.loop.train_step: network, filter, loss, backward, clipping,
  Adam) with that filter. With --ab the previous kernels (bench/_train_reference.py) alternate with the new
  ones in the same child, with their ratios, the filter's share of a step and the largest differences of
  outputs and gradients.

Usage: nice python bench/bench_filter.py [--size 256x256] [--batch 2048 4096] [--variants bilateral nlm]
       nice python bench/bench_filter.py --size 1280x720 --parts fast --ab --no-torch --repeats 2
       nice python bench/bench_filter.py --parts train --ab --repeats 5
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # bench/ helpers, run as a script
from _memory import PeakRSS  # noqa: E402


def _inputs(height: int, width: int):
    from lbf.features import prepare_inputs
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(height, width, 8, seed=3)
    return prepare_inputs(bufs)


def _theta(rng: np.random.Generator, shape: tuple, k: int) -> np.ndarray:
    """Plausible θ: around the LBF paper's typical learned values, ±50%."""
    typical = np.array([0.005, 0.001, 0.01, 0.09, 0.8, 1.3, 0.5][:k], np.float32)
    return (typical * (0.5 + rng.random(shape + (k,)))).astype(np.float32)


def child_torch(args) -> dict:
    import torch

    from lbf.filter.config import FilterConfig
    from lbf.filter import torch_filter as tf

    h, w = args.height, args.width
    inp = _inputs(h, w)
    cfg = FilterConfig(radius=args.radius, variant=args.variant)
    img = tf.image_tensors(inp, torch.float32)
    rng = np.random.default_rng(0)
    n = args.batch[0]
    idx = torch.from_numpy(rng.choice(h * w, n, replace=n > h * w))
    ys, xs = idx // w, idx % w
    theta0 = torch.from_numpy(_theta(rng, (n,), cfg.num_theta))
    times, times_pre = [], []
    with PeakRSS() as mem:
        for _ in range(args.repeats):
            th = theta0.clone().requires_grad_()
            t = time.perf_counter()
            out = tf.filter_pixels(img, ys, xs, th, cfg, backend=args.backend)
            out.square().sum().backward()
            times.append(time.perf_counter() - t)
    res = {"what": "torch", "backend": args.backend, "variant": cfg.variant, "batch": n, "radius": cfg.radius, "size": f"{w}x{h}",
           "threads": torch.get_num_threads(), "ms_fwd_bwd": 1e3 * min(times),
           "peak_rss_added_mb": (mem.peak - mem.base) / 2**20, "peak_rss_mb": mem.peak / 2**20}
    if cfg.variant == "nlm":
        t = time.perf_counter()
        dist = tf.nlm_color_distance(img, ys, xs, cfg, backend=args.backend)
        res["ms_nlm_distance"] = 1e3 * (time.perf_counter() - t)
        for _ in range(args.repeats):
            th = theta0.clone().requires_grad_()
            t = time.perf_counter()
            tf.filter_pixels(img, ys, xs, th, cfg, color_dist=dist, backend=args.backend).square().sum().backward()
            times_pre.append(time.perf_counter() - t)
        res["ms_fwd_bwd_precomputed_distance"] = 1e3 * min(times_pre)
    return res


#: FMA-equivalent float operations per pixel pair of the filter's formula (13 feature terms, 3 colour
#: terms, exp, 4 accumulations), the yardstick for "fraction of the FMA peak" (docs/benchmarks.md).
OPS_PER_PAIR = 28


def _timed(fn, repeats: int):
    """Best wall and CPU seconds of fn() over repeats, and its last result."""
    best_wall = best_cpu = float("inf")
    out = None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        out = fn()
        best_wall = min(best_wall, time.perf_counter() - wall)
        best_cpu = min(best_cpu, time.process_time() - cpu)
    return best_wall, best_cpu, out


def child_fast(args) -> dict:
    from lbf.filter import fast
    from lbf.filter.config import FilterConfig

    h, w = args.height, args.width
    inp = _inputs(h, w)
    cfg = FilterConfig(radius=args.radius, variant=args.variant)
    theta = _theta(np.random.default_rng(0), (h, w), cfg.num_theta)
    kernels = [("new", fast.apply_filter)]
    if args.ab:  # the previous kernels (bench/_fast_reference*.py), same inputs, alternating with the new ones
        import importlib

        ref = importlib.import_module(_REFERENCES[args.ref])
        kernels.append(("old", ref.apply_filter))
    t = time.perf_counter()
    for _, fn in kernels:
        fn(inp.crop(0, 16, 0, 16), theta[:16, :16], cfg)  # JIT compile / cache load
    compile_s = time.perf_counter() - t
    pairs = fast.pairs(h, w, cfg.radius)
    res = {"what": "fast", "variant": cfg.variant, "ref": args.ref if args.ab else None, "radius": cfg.radius, "size": f"{w}x{h}", "pairs": pairs,
           "threads": _num_threads(), "compile_or_load_s": compile_s}
    outs, walls, cpus = {}, {}, {}
    with PeakRSS() as mem:
        for _ in range(args.repeats):  # alternate, so both see the same machine load
            for name, fn in kernels:
                wall, cpu, outs[name] = _timed(lambda: fn(inp, theta, cfg), 1)
                walls[name] = min(walls.get(name, float("inf")), wall)
                cpus[name] = min(cpus.get(name, float("inf")), cpu)
    for name, _ in kernels:
        per_cpu_s = pairs / cpus[name]
        res.update({f"{name}_s": walls[name], f"{name}_cpu_s": cpus[name], f"{name}_pairs_per_s": pairs / walls[name],
                    f"{name}_pairs_per_cpu_s": per_cpu_s, f"{name}_cycles_per_pair": args.ghz * 1e9 / per_cpu_s,
                    f"{name}_fma_peak_fraction": per_cpu_s * OPS_PER_PAIR / args.peak_lanes})
    res["seconds"] = walls["new"]
    res["ns_per_pair"] = 1e9 * walls["new"] / pairs
    if args.ab:
        res["old_over_new_wall"] = walls["old"] / walls["new"]
        res["old_over_new_cpu"] = cpus["old"] / cpus["new"]
        res["max_rel_diff_new_vs_old"] = float(np.max(np.abs(outs["new"] - outs["old"]) / (np.abs(outs["old"]) + 1e-3)))
    if not args.no_torch:
        import torch

        from lbf.filter import torch_filter as tf

        img = tf.image_tensors(inp, torch.float32)
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        t = time.perf_counter()
        with torch.no_grad():
            ref = tf.filter_pixels(img, ys.reshape(-1), xs.reshape(-1),
                                   torch.from_numpy(theta.reshape(-1, cfg.num_theta)), cfg).reshape(h, w, 3).numpy()
        res["torch_forward_s"] = time.perf_counter() - t
        res["speedup_vs_torch_forward"] = res["torch_forward_s"] / walls["new"]
        res["max_rel_diff_vs_torch"] = float(np.max(np.abs(outs["new"] - ref) / (np.abs(ref) + 1e-3)))
    res["peak_rss_added_mb"] = (mem.peak - mem.base) / 2**20
    res["load_1min"] = os.getloadavg()[0]
    return res


#: --ref: frozen copies of earlier lbf.filter.fast kernels, by commit
_REFERENCES = {"2dad96d": "_fast_reference_2dad96d", "ff93657": "_fast_reference_ff93657"}


def _train_images(args) -> list:
    """--images-per-batch synthetic training images of --train-size (distinct seeds), as lbf.train loads them."""
    from lbf.features import prepare_inputs
    from lbf.synthetic import synthetic_buffers
    from lbf.train.data import TrainingImage

    w, h = (int(v) for v in args.train_size.lower().split("x"))
    images = []
    for k in range(args.images_per_batch):
        bufs, ref = synthetic_buffers(h, w, 8, seed=10 + k)
        images.append(TrainingImage(f"synthetic{k}", "synthetic", 8, prepare_inputs(bufs), ref.mean, ref.var))
    return images


def child_train(args) -> dict:
    import torch

    from lbf.filter import torch_filter as tf
    from lbf.train import loop
    from lbf.train.config import TrainConfig

    # image_weight "none": the default "baseline" weights are NaN on the synthetic images (no real reference
    # noise); they only scale each image's loss, so the timing does not depend on them
    # --ab: the linear colour distance on both sides (the frozen reference has no other; the default "auto"
    # is "compressed" for the bilateral variants, which would make the two sides compute different filters)
    cfg = TrainConfig(batch_pixels=args.batch_pixels, images_per_batch=args.images_per_batch, radius=args.radius,
                      variant=args.variant, progress=False, image_weight="none",
                      color_distance="linear" if args.ab else "auto")
    fcfg = loop.filter_config_of(cfg)
    images = _train_images(args)
    bank = loop._ImageBank(images, fcfg, cfg)
    def one_by_one(fn):
        """A filter_pixels_batch that calls a per-image filter_pixels once per image (the old loop's calls)."""
        def batch(imgs, yss, xss, thetas, config, *, color_dists=None, backend="numba"):
            dists = [None] * len(imgs) if color_dists is None else color_dists
            return [fn(img, ys, xs, th, config, color_dist=d) for img, ys, xs, th, d in zip(imgs, yss, xss, thetas, dists)]
        return batch

    filters = [("new", tf.filter_pixels_batch)]  # the training loop's call: all of a step's images at once
    if args.ab:
        import _train_reference

        filters.append(("old", one_by_one(_train_reference.filter_pixels)))
    per_image = cfg.batch_pixels // cfg.images_per_batch
    rng = np.random.default_rng(0)
    batch = []  # one step's pixels and θ: the same for every filter
    for idx in range(len(images)):
        flat = torch.from_numpy(rng.integers(0, images[idx].inputs.height * images[idx].inputs.width, per_image))
        ys, xs = flat // images[idx].inputs.width, flat % images[idx].inputs.width
        theta = torch.from_numpy(_theta(rng, (per_image,), fcfg.num_theta))
        dist = (tf.nlm_color_distance(bank.tensors[idx], ys, xs, fcfg) if fcfg.variant == "nlm" else None)
        batch.append((idx, ys, xs, theta, dist, bank.reference[idx][flat]))

    def filter_step(fn):
        """The filter part of one step: forward per image, relMSE summed, one backward; (outputs, θ grads)."""
        total = torch.zeros(())
        ths = [theta.clone().requires_grad_() for _, _, _, theta, _, _ in batch]
        preds = fn([bank.tensors[b[0]] for b in batch], [b[1] for b in batch], [b[2] for b in batch], ths, fcfg,
                   color_dists=[b[4] for b in batch])
        outs = []
        for (idx, ys, xs, theta, dist, ref), out in zip(batch, preds):
            total = total + loop.relmse_loss(out, ref, cfg.loss_epsilon) / len(batch)
            outs.append(out.detach())
        total.backward()
        return torch.cat(outs).numpy(), torch.cat([t.grad for t in ths]).numpy()

    def make_state():
        data = loop.TrainData([], [], images, [], [])
        return loop.fresh_state(cfg, data)

    def whole_step(fn, state):
        saved = tf.filter_pixels_batch
        tf.filter_pixels_batch = fn  # train_step imports filter_pixels_batch from the module at each call
        try:
            loop.train_step(state, bank, cfg, fcfg, per_image)
        finally:
            tf.filter_pixels_batch = saved

    t = time.perf_counter()
    results = {name: filter_step(fn) for name, fn in filters}  # JIT compile / cache load
    compile_s = time.perf_counter() - t
    states = {name: make_state() for name, _ in filters}
    for name, fn in filters:
        whole_step(fn, states[name])
    res = {"what": "train", "variant": fcfg.variant, "radius": fcfg.radius, "train_size": args.train_size,
           "images_per_batch": cfg.images_per_batch, "pixels_per_step": per_image * cfg.images_per_batch,
           "numba_threads": _num_threads(), "torch_threads": torch.get_num_threads(), "compile_or_load_s": compile_s}
    walls, cpus, steps, step_cpus = {}, {}, {}, {}
    for _ in range(args.repeats):  # alternate, so both see the same machine load
        for name, fn in filters:
            wall, cpu, _ = _timed(lambda: filter_step(fn), 1)
            walls[name] = min(walls.get(name, float("inf")), wall)
            cpus[name] = min(cpus.get(name, float("inf")), cpu)
        for name, fn in filters:
            wall, cpu, _ = _timed(lambda: whole_step(fn, states[name]), 1)
            steps[name] = min(steps.get(name, float("inf")), wall)
            step_cpus[name] = min(step_cpus.get(name, float("inf")), cpu)
    px = per_image * cfg.images_per_batch
    for name, _ in filters:
        res.update({f"{name}_filter_ms": 1e3 * walls[name], f"{name}_filter_cpu_ms": 1e3 * cpus[name],
                    f"{name}_filter_px_per_s": px / walls[name], f"{name}_step_ms": 1e3 * steps[name],
                    f"{name}_step_cpu_ms": 1e3 * step_cpus[name], f"{name}_step_px_per_s": px / steps[name],
                    f"{name}_filter_share_of_step": walls[name] / steps[name]})
    if args.ab:
        res["filter_old_over_new"] = walls["old"] / walls["new"]
        res["step_old_over_new"] = steps["old"] / steps["new"]
        (o_new, g_new), (o_old, g_old) = results["new"], results["old"]
        res["max_rel_diff_out"] = float(np.max(np.abs(o_new - o_old) / (np.abs(o_old) + 1e-3)))
        res["max_diff_grad_over_max_grad"] = float(np.max(np.abs(g_new - g_old)) / np.max(np.abs(g_old)))
    res["load_1min"] = os.getloadavg()[0]
    return res


def _num_threads() -> int:
    from lbf import _parallel

    return _parallel.num_threads()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="256x256", help="WIDTHxHEIGHT of the synthetic input (default 256x256)")
    p.add_argument("--radius", type=int, default=27, help="filter radius (default 27: 55x55)")
    p.add_argument("--batch", type=int, nargs="+", default=[2048, 4096], help="torch batch sizes (pixels)")
    p.add_argument("--variants", nargs="+", default=["bilateral", "nlm"], choices=["bilateral", "nlm", "bilateral_color"])
    p.add_argument("--backends", nargs="+", default=["numba", "torch"], choices=["numba", "torch"],
                   help="filter_pixels backends to time (default both)")
    p.add_argument("--parts", nargs="+", default=["torch", "fast"], choices=["torch", "fast", "train"])
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions, best reported (default 3)")
    p.add_argument("--child", choices=["torch", "fast", "train"], help=argparse.SUPPRESS)
    p.add_argument("--train-size", default="128x128", help="train: WIDTHxHEIGHT of each training image (default 128x128, "
                   "the train96 renders)")
    p.add_argument("--batch-pixels", type=int, default=4096, help="train: pixels per step (lbf train's default 4096)")
    p.add_argument("--images-per-batch", type=int, default=8, help="train: images per step (lbf train's default 8)")
    p.add_argument("--variant", default="bilateral", help=argparse.SUPPRESS)
    p.add_argument("--backend", default="numba", help=argparse.SUPPRESS)
    p.add_argument("--ab", action="store_true",
                   help="fast / train: also time the previous kernels (fast: bench/_fast_reference*.py, see --ref; "
                        "train: bench/_train_reference.py) in the same child, alternating")
    p.add_argument("--ref", default="2dad96d", choices=sorted(_REFERENCES),
                   help="--ab: which previous kernels: 2dad96d (the December round's, bench/_fast_reference_2dad96d.py; "
                        "default) or ff93657 (the nlm kernel before its banded rewrite, bench/_fast_reference_ff93657.py; "
                        "bilateral variants: the current kernels on both sides)")
    p.add_argument("--no-torch", action="store_true", help="fast: skip the torch reference (its forward is slow at 720p)")
    p.add_argument("--ghz", type=float, default=2.6, help="clock for cycles per pair (default 2.6)")
    p.add_argument("--peak-lanes", type=float, default=84.5e9,
                   help="float32 FMA lanes per second of one core (default 84.5e9, measured 512-bit peak)")
    p.add_argument("--json", help="also write the results to this JSON file")
    args = p.parse_args(argv)
    try:
        args.width, args.height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size must be WIDTHxHEIGHT, got {args.size!r}", file=sys.stderr)
        return 2
    if args.child:
        res = {"torch": child_torch, "fast": child_fast, "train": child_train}[args.child](args)
        print(json.dumps(res))
        return 0
    results = []
    base = [sys.executable, os.path.abspath(__file__), "--size", args.size, "--radius", str(args.radius),
            "--repeats", str(args.repeats), "--ghz", str(args.ghz), "--peak-lanes", str(args.peak_lanes)]
    base += ["--ab"] * args.ab + ["--no-torch"] * args.no_torch + ["--ref", args.ref]
    jobs = []
    for variant in args.variants:
        if "torch" in args.parts:
            jobs += [base + ["--child", "torch", "--variant", variant, "--batch", str(b), "--backend", be]
                     for be in args.backends for b in args.batch]
        if "fast" in args.parts:
            jobs.append(base + ["--child", "fast", "--variant", variant])
        if "train" in args.parts:
            jobs.append(base + ["--child", "train", "--variant", variant, "--train-size", args.train_size,
                                "--batch-pixels", str(args.batch_pixels), "--images-per-batch", str(args.images_per_batch)])
    for cmd in jobs:
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"error: child failed: {' '.join(cmd[2:])}\n{proc.stderr[-2000:]}", file=sys.stderr)
            return 1
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(res)
        print(json.dumps({k: (float(f"{v:.4g}") if isinstance(v, float) else v) for k, v in res.items()}), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
