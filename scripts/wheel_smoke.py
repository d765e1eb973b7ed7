"""Smoke test of an installed lbf wheel, run by scripts/wheel_smoke.sh inside a fresh venv.

Usage: python wheel_smoke.py WHEEL REPO   (cwd: an empty folder outside REPO)

Checks, each as a user would run it: the wheel's contents; that lbf is imported from the venv
and not the checkout, and that no generic top-level `train`/`data_gen`/`export` module exists;
`lbf --version`; `lbf denoise` (shipped model) on a small synthetic buffer file, cold (says it
is compiling, caches in $XDG_CACHE_HOME/lbf/numba) then warm; `lbf warmup`; `lbf evaluate` on a
tiny synthetic dataset; and the one-line errors of the commands whose extras are not installed.
"""
from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

WHEEL, REPO = Path(sys.argv[1]), Path(sys.argv[2]).resolve()
VENV = Path(sys.prefix)
LBF = str(VENV / "bin" / "lbf")


def run(*cmd: str, ok: bool = True) -> subprocess.CompletedProcess:
    t0 = time.perf_counter()
    proc = subprocess.run(list(cmd), capture_output=True, text=True)
    dt = time.perf_counter() - t0
    label = " ".join(Path(c).name if c.startswith("/") else c for c in cmd)
    print(f"  {label}: exit {proc.returncode} in {dt:.1f} s", flush=True)
    if ok and proc.returncode != 0:
        sys.exit(f"FAILED: {' '.join(cmd)}\n{proc.stdout}\n{proc.stderr}")
    return proc


def check(cond: bool, what: str) -> None:
    if not cond:
        sys.exit(f"FAILED: {what}")


def main() -> None:
    cwd = Path.cwd().resolve()
    check(REPO not in cwd.parents and cwd != REPO, f"run outside the checkout (cwd {cwd})")

    names = set(zipfile.ZipFile(WHEEL).namelist())
    for want in ("lbf/models/default.onnx", "lbf/models/default.json", "lbf/models/default.selector.json",
                 "lbf/datagen/__init__.py",
                 "lbf/train/__init__.py", "lbf/export/__init__.py", "lbf/warmup.py", "lbf/_numba.py"):
        check(want in names, f"{want} in the wheel")
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    check(tops == {"lbf"}, f"the wheel installs only the lbf package (found {sorted(tops)})")

    print("imports", flush=True)
    where = run(sys.executable, "-c", "import lbf; print(lbf.__file__)").stdout.strip()
    check(Path(where).resolve().is_relative_to(VENV.resolve()), f"lbf imported from the venv, not {where}")
    for generic in ("train", "data_gen", "export"):
        proc = run(sys.executable, "-c", f"import {generic}", ok=False)
        check(proc.returncode != 0 and "ModuleNotFoundError" in proc.stderr, f"`import {generic}` must fail")

    print("lbf --version", flush=True)
    version = run(LBF, "--version").stdout
    print("    " + version.strip().replace("\n", "\n    "))
    for name in ("lbf 0.1.0", "mitsuba", "drjit", "torch", "onnxruntime", "numba", "OpenEXR", "pyoidn",
                 "mitsuba variant"):
        check(name in version, f"--version mentions {name}")
    check("not installed" in version, "--version says 'not installed' for the extras this venv lacks")

    print("lbf denoise (shipped model)", flush=True)
    from lbf import exr
    from lbf.synthetic import synthetic_buffers, write_synthetic_dataset

    buffers, _ = synthetic_buffers(48, 48, spp=8, seed=3)
    exr.write_buffers("noisy.exr", buffers)
    cold = run(LBF, "denoise", "noisy.exr", "-o", "cold.exr", "-q")
    check("compiling numba kernels" in cold.stderr, f"a cold first call says it compiles:\n{cold.stderr}")
    warm = run(LBF, "denoise", "noisy.exr", "-o", "warm.exr", "-q")
    check("compiling" not in warm.stderr, f"a warm call does not compile:\n{warm.stderr}")
    import numpy as np

    a, b = exr.read_rgb("cold.exr"), exr.read_rgb("warm.exr")
    check(a.shape == (48, 48, 3) and np.isfinite(a).all() and np.array_equal(a, b), "denoised image")
    cache = Path(os.environ["XDG_CACHE_HOME"]) / "lbf" / "numba"
    check(len(list(cache.rglob("*.nbi"))) > 0, f"numba cache written under {cache}")
    site = [p for p in VENV.rglob("*.nbi")]
    check(not site, f"nothing cached inside site-packages ({site[:2]})")
    out = run(LBF, "warmup", "--methods", "lbf-select").stderr  # the method lbf denoise ran (its default)
    check("already cached" in out, f"lbf warmup finds the kernels cached:\n{out}")

    print("lbf evaluate (tiny synthetic set)", flush=True)
    write_synthetic_dataset("data", scenes=2, size=32, spp_levels=(4,), seed=5)
    run(LBF, "evaluate", "--data", "data", "--out", "report", "--methods", "lbf", "noisy", "oidn",
        "--no-equal-time", "--no-progress")
    with open("report/results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    check(len(rows) == 6 and all(r["status"] == "ok" for r in rows),
          f"results.csv: 2 scenes x 3 methods, all ok ({[(r['method'], r['status']) for r in rows]})")
    check(Path("report/report.html").stat().st_size > 1000, "report.html written")

    print("missing extras (this venv has neither render nor train)", flush=True)
    for cmd, extra in ((["render", "scene.xml", "--spp", "4", "--out", "r.exr"], "render"),
                       (["datagen", "--out", "gen", "--scenes", "1"], "render"),
                       (["train", "--data", "data", "--out", "run"], "train"),
                       (["export", "run", "--out", "m.onnx"], "train")):
        proc = run(LBF, *cmd, ok=False)
        err = proc.stderr.strip()
        check(proc.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1
              and f"needs the '{extra}' extra" in err and "pip install" in err,
              f"lbf {cmd[0]}: one-line missing-extra error, exit 2 (got {proc.returncode}: {err})")
    usage = run(LBF, "--help").stdout
    for name in ("datagen", "render", "train", "export", "denoise", "evaluate", "warmup"):
        check(f"  {name} " in usage, f"lbf --help lists {name}")
    print("wheel smoke test: all checks passed")


if __name__ == "__main__":
    main()
