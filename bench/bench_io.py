"""`lbf denoise` start-up, read and write: this tree against another checkout's `lbf`, alternating, same run.

Each run is one `lbf denoise` process (interpreter start, imports, EXR read, denoise,
EXR write: what a user waits for), timed from outside; peak RSS from os.wait4. The two
commands (``--baseline``, e.g. main's ``.venv/bin/lbf``, and ``--candidate``, default this
tree's) alternate, so both see the same machine load. Inputs: the `lbf.synthetic` toy
scene at ``--spp`` written twice, ZIP-compressed (what lbf wrote before it wrote
uncompressed files) and uncompressed. Outputs of the two commands are compared pixel for
pixel. With ``--oidn-inprocess`` the bench also times an in-process ``pyoidn.denoise`` of
the same colour/albedo/normal (hdr, quality high), the floor `--method oidn` is measured
against. Example:

    nice .venv/bin/python bench/bench_io.py --baseline $MAIN/.venv/bin/lbf --methods noisy oidn --repeats 3

($MAIN: a checkout of main with its own venv.)
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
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
from lbf.synthetic import synthetic_buffers  # noqa: E402


def run_once(lbf: str, inp: Path, out: Path, method: str, extra: list[str]) -> tuple[float, float, str]:
    """(wall s, peak RSS MiB, summary line) of one `lbf denoise` process.

    Peak RSS comes from GNU time (``/usr/bin/time -f %M``): the rusage of a child forked from this
    (large) process would report this process's size.
    """
    args = [lbf, "denoise", str(inp), "-o", str(out), "--method", method, "--force", *extra]
    t0 = time.perf_counter()
    res = subprocess.run(["/usr/bin/time", "-f", "MAXRSS_KB %M", *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    lines = res.stderr.strip().splitlines()
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({res.returncode}): {lines[-3:]}")
    rss = next(float(x.split()[1]) / 1024.0 for x in reversed(lines) if x.startswith("MAXRSS_KB"))
    summary = next((x for x in reversed(lines) if " -> " in x), "")
    return wall, rss, summary


def oidn_inprocess(path: Path, repeats: int) -> list[float]:
    """Seconds of pyoidn.denoise on the file's colour, albedo and normal means (arrays read beforehand).

    The first entry is the first call (OIDN device and filter set-up included), then ``repeats`` warm calls.
    """
    from lbf.oidn import import_pyoidn

    pyoidn = import_pyoidn()

    b = exr.read_buffers(path, stats=[ch.stat_key(f, ch.MEAN) for f in (ch.COLOR, ch.TEXTURE1, ch.NORMAL)])
    color = np.ascontiguousarray(np.maximum(b.color, 0), np.float32)
    albedo = np.ascontiguousarray(np.clip(b[ch.TEXTURE1].mean, 0, 1), np.float32)
    normal = np.ascontiguousarray(np.clip(b[ch.NORMAL].mean, -1, 1), np.float32)
    t0 = time.perf_counter()
    pyoidn.denoise(color, albedo, normal, hdr=True, quality="high")  # device and filter set-up, once
    times = [time.perf_counter() - t0]
    for _ in range(repeats):
        t0 = time.perf_counter()
        pyoidn.denoise(color, albedo, normal, hdr=True, quality="high")
        times.append(time.perf_counter() - t0)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, help="the other checkout's `lbf` executable (e.g. main's venv)")
    p.add_argument("--candidate", default=str(REPO / ".venv" / "bin" / "lbf"), help="default: this tree's venv")
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--spp", type=int, default=8)
    p.add_argument("--methods", nargs="+", default=["noisy", "oidn"])
    p.add_argument("--inputs", nargs="+", default=["zip", "none"], choices=["zip", "none"])
    p.add_argument("--repeats", type=int, default=3, help="runs per command, alternating (default 3)")
    p.add_argument("--extra", default="", help="more `lbf denoise` options, e.g. '--model m.onnx' for lbf")
    p.add_argument("--oidn-inprocess", action="store_true", help="also time an in-process pyoidn.denoise")
    p.add_argument("--workdir", default=None)
    p.add_argument("--record", default=None, help="append the summary as one JSON line to this file")
    args = p.parse_args(argv)

    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_io_"))
    work.mkdir(parents=True, exist_ok=True)
    bufs, _ = synthetic_buffers(args.height, args.width, args.spp, seed=0)
    inputs = {}
    for comp in args.inputs:
        path = work / f"in_{args.height}x{args.width}_{comp}.exr"
        if not path.exists():
            exr.write_buffers(path, bufs, compression=comp)
        inputs[comp] = path
        print(f"input {path.name}: {path.stat().st_size / 2**20:.0f} MiB", flush=True)
    del bufs
    extra = args.extra.split()
    rows = []
    for method in args.methods:
        for comp, inp in inputs.items():
            runs: dict[str, list[tuple[float, float]]] = {"baseline": [], "candidate": []}
            lines = {}
            for _ in range(args.repeats):
                for who in ("baseline", "candidate"):
                    exe = getattr(args, who)
                    wall, rss, line = run_once(exe, inp, work / f"out_{who}.exr", method,
                                               extra if method in ("lbf", "cbf") else [])
                    runs[who].append((wall, rss))
                    lines[who] = line
            same = bool(np.array_equal(exr.read_rgb(work / "out_baseline.exr"), exr.read_rgb(work / "out_candidate.exr")))
            row = {"method": method, "input": comp, "identical_output": same, "load_avg_1min": os.getloadavg()[0]}
            for who, rs in runs.items():
                row[f"{who}_wall_s"] = [round(w, 3) for w, _ in rs]
                row[f"{who}_median_s"] = round(statistics.median(w for w, _ in rs), 3)
                row[f"{who}_peak_rss_mib"] = round(max(r for _, r in rs), 1)
                row[f"{who}_split"] = lines[who].split(": ", 1)[-1]
            rows.append(row)
            print(f"{method:>5} {comp:>4}: baseline {row['baseline_median_s']:.2f} s {row['baseline_peak_rss_mib']:.0f} MiB"
                  f" | candidate {row['candidate_median_s']:.2f} s {row['candidate_peak_rss_mib']:.0f} MiB"
                  f" | ratio {row['baseline_median_s'] / row['candidate_median_s']:.2f}x | identical {same}"
                  f" | load {row['load_avg_1min']:.1f}", flush=True)
            print(f"        baseline  {row['baseline_split']}\n        candidate {row['candidate_split']}", flush=True)
    summary = {"height": args.height, "width": args.width, "spp": args.spp, "cpus": os.cpu_count(), "rows": rows,
               "baseline": args.baseline, "candidate": args.candidate}
    if args.oidn_inprocess:
        t = oidn_inprocess(next(iter(inputs.values())), args.repeats)
        summary["oidn_inprocess_s"] = [round(x, 3) for x in t]
        print(f"in-process pyoidn.denoise: first call {t[0]:.2f} s, then {', '.join(f'{x:.2f}' for x in t[1:])} s "
              f"(load {os.getloadavg()[0]:.1f})")
    print(f"load average (1/5/15 min) at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} "
          f"on {os.cpu_count()} cores")
    if args.record:
        with open(args.record, "a") as f:
            f.write(json.dumps(summary) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
