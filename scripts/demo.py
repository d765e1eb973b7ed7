#!/usr/bin/env python3
"""The main job on built-in defaults: render a small dataset, train, export, denoise, report.

Every step is an ``lbf`` command that resumes when rerun, so an interrupted demo
continues where it stopped. Output goes to ``out/demo/`` (override with
``--out``). Budget: under 15 minutes on a 2-core machine.
"""
from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import time
from pathlib import Path

RES = ["64", "64"]
SPP = ["4", "8", "16", "32"]


def steps(out: Path) -> list[tuple[str, list[str]]]:
    train_data, test_data, run = out / "data/train", out / "data/test", out / "run"
    model = out / "model.onnx"
    return [
        ("render the training set", ["datagen", "--out", str(train_data), "--scenes", "8", "--res", *RES,
                                     "--spp", *SPP, "--ref-spp", "512", "--seed", "0", "--workers", "2"]),
        ("render the test set", ["datagen", "--out", str(test_data), "--scenes", "4", "--res", *RES,
                                 "--spp", *SPP, "--ref-spp", "1024", "--seed", "9000", "--workers", "2",
                                 "--samples-spp", "8", "--families", "dof", "glossy", "textured", "motion"]),
        ("train a small model", ["train", "--data", str(train_data), "--out", str(run), "--spp", *SPP,
                                 "--val-scenes", "2", "--epochs", "8", "--steps-per-epoch", "50",
                                 "--batch-pixels", "2048", "--images-per-batch", "4", "--lr", "0.01"]),
        ("export it to ONNX", ["export", str(run), "--out", str(model), "--force"]),
        ("train lbf-select's blend for it", ["train-selector", "--data", str(train_data), "--out", str(out / "selector"),
                                             "--model", str(model), "--steps", "300", "--install"]),
        ("denoise one test image", ["denoise", "FIRST_TEST_IMAGE", "--out", str(out / "denoised.exr"),
                                    "--model", str(model), "--force"]),
        ("evaluate every method", ["evaluate", "--data", str(test_data), "--methods", "lbf", "lbf-select", "cbf",
                                   "nfor", "rdfc", "rpf", "rhf", "sure", "lwr", "amld", "gem", "nlm", "oidn", "noisy",
                                   "--spp", *SPP, "--out", str(out / "report"), "--model", str(model)]),
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    args = p.parse_args(argv)
    t_all = time.perf_counter()
    for title, cmd in steps(args.out):
        if "FIRST_TEST_IMAGE" in cmd:
            first = sorted((args.out / "data/test/scenes").glob("*/spp0008.exr"))
            if not first:
                print("demo: no test image was rendered", file=sys.stderr)
                return 1
            cmd = [str(first[0]) if c == "FIRST_TEST_IMAGE" else c for c in cmd]
        full = [sys.executable, "-m", "lbf", *cmd]
        print(f"\n== {title}: lbf {shlex.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(full)
        print(f"== {title}: {'done' if rc == 0 else f'FAILED (exit {rc})'} in {time.perf_counter() - t0:.0f} s",
              flush=True)
        if rc != 0:
            return rc
    report = args.out / "report" / "report.html"
    print(f"\ndemo finished in {time.perf_counter() - t_all:.0f} s")
    print(f"report: {report.resolve()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
