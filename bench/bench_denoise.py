"""End-to-end `lbf denoise` against Intel OIDN on the same input, in the same run.

Each method runs as its own `python -m lbf denoise` process (interpreter start,
imports, EXR read, denoise, EXR write: what a user waits for), on one synthetic
noisy buffer file. Reported per method: wall seconds, the CLI's own read/denoise/
write split, and the process's peak RSS (os.wait4). The ratios lbf-select/oidn
(lbf denoise's default method) and lbf/oidn are the result; absolute seconds only
orient (the machine is shared).

Inputs larger than the 720x1280 toy scene are made by repeating it (screen
positions rewritten), which costs the same per pixel as real content.

Without --model a seeded, freshly initialised LBFNet is exported (θ near
the LBF paper's typical values): the speed of the network and filter does not depend
on the weights. Such a model has no selector, so lbf-select then blends three candidates
by the soft minimum instead of the shipped five with the learned blend: time the
shipped pair with --model lbf/models/default.onnx. Example:

    nice .venv/bin/python bench/bench_denoise.py --width 1280 --height 720
    nice .venv/bin/python bench/bench_denoise.py --width 3840 --height 2160 --methods lbf
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from lbf import channels as ch  # noqa: E402
from lbf import exr  # noqa: E402
from lbf.buffers import buffers_from_arrays  # noqa: E402
from lbf.synthetic import synthetic_buffers  # noqa: E402

_SPLIT = re.compile(r"setup ([\d.]+) s, read ([\d.]+) s, denoise ([\d.]+) s, write ([\d.]+) s")


def make_input(path: Path, height: int, width: int, spp: int, seed: int) -> None:
    """Write a (height, width) noisy buffer file: the toy scene, repeated when larger than 720x1280."""
    bh, bw = min(height, 720), min(width, 1280)
    base, _ = synthetic_buffers(bh, bw, spp, seed=seed)
    ry, rx = -(-height // bh), -(-width // bw)
    arrays = {}
    for feat in ch.PRIMARY_FEATURES:
        for stat in ch.STATS:
            a = base[feat].stat(stat)
            arrays[f"{feat}.{stat}"] = np.tile(a, (ry, rx, 1))[:height, :width] if (ry, rx) != (1, 1) else a
    if (ry, rx) != (1, 1):  # repeated screen positions would be wrong: shift each copy to its raster place
        y, x = np.mgrid[0:height, 0:width].astype(np.float32)
        off = np.stack([x - (x % bw), y - (y % bh)], -1)
        for stat in (ch.MEAN, ch.HALF0, ch.HALF1):
            arrays[f"{ch.SCREEN}.{stat}"] = arrays[f"{ch.SCREEN}.{stat}"] + off
    bufs = buffers_from_arrays(arrays, spp, dict(base.attributes, scene_id=f"bench-{height}x{width}"))
    del arrays, base
    exr.write_buffers(path, bufs)


def default_model(path: Path, seed: int = 0) -> Path:
    """Export a seeded fresh LBFNet (torch is used here, in the benchmark process only)."""
    import torch

    from lbf.export.onnx_export import export_checkpoint
    from lbf.config import config_to_dict
    from lbf.filter.config import FilterConfig
    from lbf.model import LBFNet

    torch.manual_seed(seed)
    net = LBFNet()
    ckpt = {**net.to_checkpoint(), "filter_config": config_to_dict(FilterConfig()),
            "feature_names": list(ch.SECONDARY_FEATURE_NAMES), "train_config": {"bench_seed": seed}}
    export_checkpoint(ckpt, path)
    return path


# `lbf denoise` as the `lbf` command runs it (lbf.cli.main() without arguments: its own process, with the
# process-wide set-up and end_process), then the process's own peak RSS, written by an atexit handler (end_process
# runs them). VmHWM is per address space; getrusage/wait4's ru_maxrss would also count the forked copy of this
# (torch-loaded) process.
_WRAPPER = ("import atexit, sys; atexit.register(lambda: sys.stderr.write([l for l in open('/proc/self/status') "
            "if l.startswith('VmHWM')][0])); sys.argv = ['lbf'] + sys.argv[1:]; from lbf.cli import main; "
            "sys.exit(main())")
_HWM = re.compile(r"VmHWM:\s+(\d+) kB")


def run_denoise(inp: Path, out: Path, method: str, extra: list[str], log: Path, repo: Path = REPO) -> dict:
    """One `lbf denoise` process of checkout ``repo``: wall time, the CLI's setup/read/denoise/write split, peak RSS."""
    args = ["denoise", str(inp), "-o", str(out), "--method", method, "--force", *extra]
    env = dict(os.environ, PYTHONPATH=str(repo))
    python = sys.executable if repo == REPO else str(repo / ".venv" / "bin" / "python")
    with open(log, "w") as err:
        t0 = time.perf_counter()
        rc = subprocess.run([python, "-c", _WRAPPER, *args], stdout=subprocess.DEVNULL, stderr=err,
                            env=env).returncode
        wall = time.perf_counter() - t0
    text = log.read_text()
    if rc != 0:
        raise RuntimeError(f"{method} failed ({rc}): {text.strip().splitlines()[-1:]}")
    m = _SPLIT.search(text)
    split = dict(zip(("setup_s", "read_s", "denoise_s", "write_s"), map(float, m.groups()))) if m else {}
    hwm = _HWM.search(text)
    return {"method": method, "wall_s": wall, **split,
            "peak_rss_mb": int(hwm.group(1)) / 1024.0 if hwm else float("nan"), "command": "lbf " + " ".join(args)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default=None, help="ONNX model (default: export a seeded fresh LBFNet)")
    p.add_argument("--methods", nargs="+", default=["lbf-select", "lbf", "oidn"],
                   help="methods to run (default: lbf-select, lbf denoise's default, lbf and oidn)")
    p.add_argument("--tile", default="auto", help="--tile for lbf/cbf (default auto, as lbf denoise)")
    p.add_argument("--workdir", default=None, help="where inputs/outputs go (default: a temporary folder)")
    p.add_argument("--record", default=None, help="append the result as one JSON line to this file")
    p.add_argument("--input", default=None, help="an existing noisy buffer file to use (default: write one)")
    p.add_argument("--repo", default=None,
                   help="run the `lbf denoise` of this checkout (its .venv/bin/python; default: this tree)")
    args = p.parse_args(argv)
    repo = Path(args.repo).resolve() if args.repo else REPO

    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_denoise_"))
    work.mkdir(parents=True, exist_ok=True)
    inp = Path(args.input) if args.input else work / f"input_{args.height}x{args.width}_spp{args.spp}.exr"
    t0 = time.perf_counter()
    if not args.input:
        make_input(inp, args.height, args.width, args.spp, args.seed)
    print(f"input {inp} ({inp.stat().st_size / 2**20:.0f} MiB) ready in {time.perf_counter() - t0:.1f} s; "
          f"code under test: {repo}", flush=True)
    model = Path(args.model) if args.model else default_model(work / "bench_model.onnx", args.seed)
    results = []
    for method in args.methods:
        extra = ["--tile", str(args.tile)] if method in ("lbf", "lbf-select", "cbf") else []
        if method in ("lbf", "lbf-select"):
            extra += ["--model", str(model)]
        r = run_denoise(inp, work / f"out_{method}.exr", method, extra, work / f"{method}.log", repo)
        results.append(r)
        print(f"{method:>10}: wall {r['wall_s']:8.2f} s  (setup {r.get('setup_s', float('nan')):.2f}, "
              f"read {r.get('read_s', float('nan')):.2f}, "
              f"denoise {r.get('denoise_s', float('nan')):.2f}, write {r.get('write_s', float('nan')):.2f})  "
              f"peak RSS {r['peak_rss_mb']:.1f} MiB", flush=True)
    by = {r["method"]: r for r in results}
    summary = {"height": args.height, "width": args.width, "spp": args.spp, "tile": args.tile, "repo": str(repo),
               "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0], "results": results}
    for name in ("lbf-select", "lbf"):  # lbf denoise's default method first, then the network's θ alone
        if name not in by or "oidn" not in by:
            continue
        key = name.replace("-", "_")
        summary[f"ratio_wall_{key}_over_oidn"] = by[name]["wall_s"] / by["oidn"]["wall_s"]
        if "denoise_s" in by[name] and "denoise_s" in by["oidn"]:
            summary[f"ratio_denoise_{key}_over_oidn"] = by[name]["denoise_s"] / by["oidn"]["denoise_s"]
        print(f"{name} / oidn: wall {summary[f'ratio_wall_{key}_over_oidn']:.1f}x"
              + (f", denoise stage {summary[f'ratio_denoise_{key}_over_oidn']:.1f}x"
                 if f"ratio_denoise_{key}_over_oidn" in summary else ""))
    print(f"load average (1 min) at the end: {summary['load_avg_1min']:.1f} on {os.cpu_count()} cores")
    if args.record:
        with open(args.record, "a") as f:
            f.write(json.dumps(summary) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
