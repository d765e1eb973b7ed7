"""Install-level behaviour: the package list, numba's cache set-up, `lbf --version`, missing extras.

The wheel itself is built, installed and run outside the checkout by scripts/wheel_smoke.sh (CI).
"""
from __future__ import annotations

import importlib
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LBF = [sys.executable, "-m", "lbf"]


def _pyproject() -> dict:
    with open(REPO / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def test_every_subpackage_is_listed_in_pyproject():
    """Each folder with an __init__.py under lbf/, data_gen/, train/, export/ is in `packages`."""
    tool = _pyproject()["tool"]["setuptools"]
    listed = set(tool["packages"])
    folder_of = {name: folder for name, folder in tool["package-dir"].items()}
    folder_of.setdefault("lbf", "lbf")
    assert folder_of == {"lbf": "lbf", "lbf.datagen": "data_gen", "lbf.train": "train", "lbf.export": "export"}
    found = set()
    for root_name, folder in folder_of.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            if any(part in ("__pycache__",) or part.startswith(".") for part in rel.parts):
                continue
            found.add(".".join((root_name, *rel.parts)))
    assert "lbf.baselines" in found and "lbf.train" in found  # the walk works
    missing = sorted(found - listed)
    assert not missing, f"add to [tool.setuptools] packages in pyproject.toml: {missing}"
    for name in sorted(listed - found):  # data-only folders (lbf.models) need no __init__.py
        top = next(t for t in sorted(folder_of, key=len, reverse=True) if name == t or name.startswith(t + "."))
        folder = REPO / folder_of[top] / Path(*name[len(top):].split(".")[1:])
        assert folder.is_dir(), f"{name} is listed but {folder} does not exist"


def test_package_data_covers_the_shipped_model():
    data = _pyproject()["tool"]["setuptools"]["package-data"]["lbf"]
    assert "models/*.onnx" in data and "models/*.json" in data
    assert (REPO / "lbf" / "models" / "default.onnx").is_file()
    # every non-Python file inside the lbf package must be matched by a package-data pattern
    extra = [p.relative_to(REPO / "lbf") for p in (REPO / "lbf").rglob("*")
             if p.is_file() and p.suffix not in (".py", ".pyc", ".nbi", ".nbc") and "__pycache__" not in p.parts]
    unmatched = [str(p) for p in extra if not any(p.match(pat) for pat in data)]
    assert not unmatched, f"files in lbf/ that the wheel would not contain: {unmatched}"


def _kernel_modules() -> list[str]:
    """Every lbf module whose source mentions njit (found by reading, so a new one cannot be missed)."""
    names = []
    for path in sorted((REPO / "lbf").rglob("*.py")):
        if path.name != "_numba.py" and "njit" in path.read_text():
            names.append(".".join(path.relative_to(REPO).with_suffix("").parts))
    return names


def test_every_numba_kernel_is_cached_on_disk():
    """A kernel without cache=True would compile again in every process (tens of seconds)."""
    from numba.core.caching import NullCache
    from numba.core.registry import CPUDispatcher

    checked, uncached = 0, []
    modules = _kernel_modules()
    assert "lbf.filter.fast" in modules and "lbf.baselines._rpf_kernels" in modules
    for name in modules:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if not isinstance(obj, CPUDispatcher) or obj.py_func.__module__ != name:
                continue
            if obj.targetoptions.get("inline") == "always":
                continue  # inlined into its callers' cached code
            checked += 1
            if isinstance(obj._cache, NullCache):
                uncached.append(f"{name}.{attr}")
    assert checked >= 20
    assert not uncached, f"numba kernels without cache=True (use lbf._numba.njit): {uncached}"


def test_project_njit_caches_by_default(tmp_path):
    from numba.core.caching import NullCache

    from lbf._numba import njit

    def twice(x):
        return 2 * x

    assert not isinstance(njit(twice)._cache, NullCache)
    assert isinstance(njit(cache=False)(twice)._cache, NullCache)


def _py(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)


def test_numba_cache_dir_defaults_to_the_user_cache(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    out = _py("import lbf, os, numba; print(os.environ['NUMBA_CACHE_DIR']); print(numba.config.CACHE_DIR)", env)
    want = str(tmp_path / "xdg" / "lbf" / "numba")
    assert out.stdout.split() == [want, want]
    assert (tmp_path / "xdg" / "lbf" / "numba").is_dir()
    # numba imported before lbf: its config is updated too
    out = _py("import numba, lbf; print(numba.config.CACHE_DIR)", env)
    assert out.stdout.strip() == want


def test_numba_cache_dir_respects_the_users_setting(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "mine"), "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    out = _py("import lbf, numba; print(numba.config.CACHE_DIR)", env)
    assert out.stdout.strip() == str(tmp_path / "mine")
    assert not (tmp_path / "xdg").exists()


def test_numba_cache_dir_left_alone_when_unwritable(tmp_path, monkeypatch):
    from lbf import _numba

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))  # mkdir under a regular file fails
    assert _numba.configure_cache() is None
    assert "NUMBA_CACHE_DIR" not in os.environ


# numpy imported after the command started, as in a fresh `lbf` process
_HUGEPAGE_PROBE = ("import lbf.cli; lbf.cli.main(['--version']); import numpy; "
                   "print(numpy._core.multiarray._get_madvise_hugepage())")


@pytest.mark.skipif(not hasattr(importlib.import_module("numpy._core.multiarray"), "_get_madvise_hugepage"),
                    reason="this numpy cannot report its huge-page setting")
def test_commands_turn_numpy_huge_pages_off_unless_the_user_chose():
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    assert _py(_HUGEPAGE_PROBE, env).stdout.split()[-1] == "False"
    assert _py(_HUGEPAGE_PROBE, {**env, "NUMPY_MADVISE_HUGEPAGE": "1"}).stdout.split()[-1] == "True"


# A 64 MiB array: by default glibc serves it with its own mmap (hblkhd) and unmaps it when freed; kept, it
# comes from the heap (arena) and its pages stay in the process after the free.
_MALLOC_PROBE = """
import ctypes, sys
import numpy as np
import lbf._memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Info
applied = lbf._memory.keep_freed_memory() if sys.argv[1] == "keep" else None
a = np.ones(64 << 18, np.float32)
held = libc.mallinfo2()
del a
freed = libc.mallinfo2()
print(applied, held.hblkhd >> 20, held.arena >> 20, freed.arena >> 20)
"""


def _malloc_probe(mode: str, env: dict[str, str]) -> tuple[str, int, int, int]:
    out = subprocess.run([sys.executable, "-c", _MALLOC_PROBE, mode], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0], int(out[1]), int(out[2]), int(out[3])


def _has_glibc_mallinfo2() -> bool:
    import ctypes

    libc = ctypes.CDLL(None)
    return hasattr(libc, "gnu_get_libc_version") and hasattr(libc, "mallinfo2")


@pytest.mark.skipif(not _has_glibc_mallinfo2(), reason="needs glibc >= 2.33 (mallinfo2)")
def test_keep_freed_memory_serves_large_arrays_from_the_heap_and_keeps_them():
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    applied, mapped, heap, heap_after_free = _malloc_probe("default", env)
    assert applied == "None" and mapped >= 64 and heap_after_free < 64  # glibc's default: mmap, then unmap
    applied, mapped, heap, heap_after_free = _malloc_probe("keep", env)
    assert applied == "True" and mapped < 64 and heap >= 64 and heap_after_free >= 64
    # the user's own malloc tunables win: nothing is changed
    applied, mapped, _, _ = _malloc_probe("keep", {**env, "GLIBC_TUNABLES": "glibc.malloc.trim_threshold=0"})
    assert applied == "False" and mapped >= 64


def test_only_the_denoise_command_keeps_freed_memory_and_only_in_its_own_process(monkeypatch):
    from lbf import _memory, cli

    calls: list[str] = []
    monkeypatch.setattr(_memory, "keep_freed_memory", lambda: calls.append("kept") or True)

    def run(argv: list[str] | None) -> None:
        with pytest.raises(SystemExit) as done:  # argparse's --help exits 0
            cli.main(argv)
        assert done.value.code == 0

    run(["denoise", "--help"])  # an in-process caller: its allocator is left alone
    monkeypatch.setattr(sys, "argv", ["lbf", "warmup", "--help"])
    run(None)
    assert calls == []
    monkeypatch.setattr(sys, "argv", ["lbf", "denoise", "--help"])
    run(None)
    assert calls == ["kept"]


# numba's first kernel load checks for BLAS by importing scipy.linalg.cython_blas; preloaded, that check must
# neither import scipy.linalg nor lose numba's BLAS (np.dot in a kernel), and scipy.linalg must import as usual.
_BLAS_PROBE = """
import sys
from lbf._numba import preload_blas_module
loaded = preload_blas_module()
import numba
import numpy as np
def dot(a, b):
    return np.dot(a, b)
value = numba.njit(dot)(np.arange(4.0), np.arange(4.0))
linalg_imported = "scipy.linalg" in sys.modules
import scipy.linalg
from scipy.linalg import cython_blas
solved = scipy.linalg.solve(np.eye(2) * 2.0, np.ones(2))
print(loaded, linalg_imported, value, cython_blas is sys.modules["scipy.linalg.cython_blas"], solved.tolist(),
      preload_blas_module())
"""


def test_preloaded_blas_module_spares_the_scipy_linalg_import_and_keeps_numbas_blas():
    pytest.importorskip("scipy")
    out = _py(_BLAS_PROBE, dict(os.environ)).stdout.split("\n")[-2]
    # loaded here; numba's first compile did not import scipy.linalg; 0 + 1 + 4 + 9 = 14; then the usual scipy;
    # a second call does nothing (scipy.linalg is there now)
    assert out == "True False 14.0 True [0.5, 0.5] False"


def test_commands_that_run_kernels_preload_the_blas_module_only_in_their_own_process(monkeypatch):
    from lbf import _numba, cli

    calls: list[str] = []
    monkeypatch.setattr(_numba, "preload_blas_module", lambda: calls.append("preloaded") or True)

    def run(argv: list[str] | None) -> None:
        with pytest.raises(SystemExit) as done:
            cli.main(argv)
        assert done.value.code == 0

    run(["denoise", "--help"])  # in-process: the caller's imports are left alone
    monkeypatch.setattr(sys, "argv", ["lbf", "warmup", "--help"])  # compiles, but is not a kernel-running command
    run(None)
    assert calls == []
    for name in ("denoise", "evaluate", "train"):
        monkeypatch.setattr(sys, "argv", ["lbf", name, "--help"])
        run(None)
    assert calls == ["preloaded"] * 3


def test_first_compile_notice_is_printed_once_and_only_for_lbf_kernels(monkeypatch):
    from numba import njit as plain_njit
    from numba.core import event

    from lbf import _numba

    monkeypatch.setattr(_numba, "_notified", False)
    said: list[str] = []
    listener = _numba.notify_first_compile("nlm", say=said.append)
    try:
        def foreign(x):
            return x + 1

        plain_njit(foreign)(1)
        assert said == []  # not an lbf kernel

        def mine(x):
            return x + 2

        def mine2(x):
            return x + 3

        mine.__module__ = mine2.__module__ = "lbf.tests_dummy"
        assert plain_njit(mine)(1) == 3
        assert plain_njit(mine2)(1) == 4
        assert len(said) == 1
        assert f"about {_numba.COLD_SECONDS['nlm']} s" in said[0] and "lbf warmup" in said[0]
    finally:
        event.unregister("numba:compile", listener)


def test_version_lists_every_package_without_importing_them():
    code = ("import sys; from lbf.cli import main; main(['--version']); "
            "heavy = [m for m in ('torch', 'mitsuba', 'drjit', 'onnxruntime', 'numba', 'OpenEXR') if m in sys.modules]; "
            "print('IMPORTED', heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.startswith("lbf 0.1.0\n")
    for name in ("mitsuba", "drjit", "torch", "onnxruntime", "numba", "OpenEXR", "pyoidn"):
        assert f"  {name} " in out
    assert "mitsuba variant: " in out and "numba cache: " in out
    assert "IMPORTED []" in out


def test_version_says_not_installed(monkeypatch):
    from importlib import metadata

    from lbf import cli

    real = metadata.version

    def fake(dist):
        if dist in ("torch", "mitsuba"):
            raise metadata.PackageNotFoundError(dist)
        return real(dist)

    monkeypatch.setattr(metadata, "version", fake)
    text = cli.version_report()
    assert "  torch        not installed" in text
    assert "mitsuba variant: none (mitsuba not installed)" in text
    assert "  numba        " + real("numba") in text


def test_planned_variant_without_llvm(monkeypatch):
    from lbf.datagen import mitsuba_setup as ms

    monkeypatch.setattr(ms, "_active", None)
    monkeypatch.delenv("LBF_MITSUBA_VARIANT", raising=False)
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    monkeypatch.setattr(ms, "find_llvm19", lambda: None)
    assert ms.planned_variant().startswith("scalar_rgb (fallback")
    monkeypatch.setattr(ms, "find_llvm19", lambda: "/x/libLLVM.so.19.1")
    assert ms.planned_variant() == "llvm_ad_rgb (default; LLVM /x/libLLVM.so.19.1)"
    monkeypatch.setenv("LBF_MITSUBA_VARIANT", "scalar_rgb")
    assert ms.planned_variant() == "scalar_rgb (LBF_MITSUBA_VARIANT)"


def _blocked_env(tmp_path: Path, modules: list[str]) -> dict[str, str]:
    """An environment whose Python sees ``modules`` as not installed (sitecustomize blocks them)."""
    site = tmp_path / "block"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(
        "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in modules))
    return {**os.environ, "PYTHONPATH": str(site)}


MISSING = [
    (["render", "scene.xml", "--spp", "4", "--out", "r.exr"], ["mitsuba", "drjit"], "render", "mitsuba"),
    (["datagen", "--out", "gen", "--scenes", "1"], ["mitsuba"], "render", "mitsuba"),
    (["datagen", "--out", "gen", "--scenes", "1"], ["drjit"], "render", "drjit"),
    (["train", "--data", "d", "--out", "run"], ["torch"], "train", "torch"),
    (["export", "run", "--out", "m.onnx"], ["onnx"], "train", "onnx"),
    (["export", "run", "--out", "m.onnx"], ["torch"], "train", "torch"),
]


@pytest.mark.parametrize("argv,blocked,extra,module", MISSING, ids=lambda v: "-".join(v) if isinstance(v, list) else v)
def test_missing_extra_is_one_line(tmp_path, argv, blocked, extra, module):
    proc = subprocess.run(LBF + argv, env=_blocked_env(tmp_path, blocked), cwd=tmp_path,
                          capture_output=True, text=True)
    err = proc.stderr.strip()
    assert proc.returncode == 2, err
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"lbf {argv[0]}: error: ")
    assert f"needs the '{extra}' extra ({module} is not installed): " in err
    assert (f"pip install 'lbf[{extra}]'" in err) if extra != "train" else ("pip install torch==2.13.0 'lbf[train]'" in err)


def test_help_lists_every_command_without_the_extras(tmp_path):
    from lbf.cli import SUBCOMMANDS

    proc = subprocess.run(LBF + ["--help"], env=_blocked_env(tmp_path, ["mitsuba", "drjit", "torch", "onnx"]),
                          capture_output=True, text=True, check=True)
    for name in SUBCOMMANDS:
        assert f"\n  {name} " in proc.stdout
    assert "warmup" in SUBCOMMANDS


def test_init_mitsuba_names_the_extra(monkeypatch):
    from lbf.datagen import mitsuba_setup as ms
    from lbf.errors import MissingExtraError

    monkeypatch.setattr(ms, "_active", None)
    monkeypatch.setitem(sys.modules, "mitsuba", None)
    with pytest.raises(MissingExtraError, match=r"rendering needs the 'render' extra \(mitsuba is not installed\)"):
        ms.init_mitsuba()


def test_warmup_refuses_methods_without_kernels():
    proc = subprocess.run(LBF + ["warmup", "--methods", "oidn"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("lbf warmup: error: --methods oidn: no numba kernels to warm; "
                                   "choose from lbf lbf-select cbf sure lwr nlm rpf amld rhf gem rdfc nfor")


def test_warmup_work_items_and_bad_jobs():
    from lbf import warmup

    args = warmup.build_parser().parse_args(["--methods", "nlm", "sure", "nlm", "--train-variants", "nlm",
                                             "--train-dtypes", "float32", "float64", "--jobs", "2"])
    assert warmup._work_items(args) == [
        ["--methods", "--train-variants", "nlm", "--train-dtypes", "float32"],
        ["--methods", "--train-variants", "nlm", "--train-dtypes", "float64"],
        ["--methods", "nlm"], ["--methods", "sure"]]
    proc = subprocess.run(LBF + ["warmup", "--jobs", "0"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.strip() == "lbf warmup: error: --jobs 0: must be at least 1"


def test_warmup_in_parallel_processes_reports_each_unit():
    """Two child processes (the training filter of one variant in float32, and one method); `make test` warms
    these first, so here they are normally cache hits, but the test holds either way."""
    proc = subprocess.run(LBF + ["warmup", "--jobs", "2", "--methods", "nlm", "--train-variants", "bilateral"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0].startswith("lbf warmup: train bilateral float32: ")
    assert lines[1].startswith("lbf warmup: nlm: ")
    assert lines[2].startswith("lbf warmup: 2 unit(s) in 2 processes, ")
    assert len(lines) == 3


@pytest.mark.slow  # compiles the NLM kernels in a fresh cache: ~10 s idle, a minute on a loaded machine
def test_cold_call_says_it_compiles_and_warm_call_does_not(tmp_path):
    from lbf import exr
    from lbf.synthetic import synthetic_buffers

    buffers, _ = synthetic_buffers(24, 24, spp=4, seed=1)
    exr.write_buffers(tmp_path / "in.exr", buffers)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    cmd = LBF + ["denoise", str(tmp_path / "in.exr"), "-o", str(tmp_path / "o.exr"), "--method", "nlm", "-q",
                 "--force"]
    cold = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    assert cold.stderr.count("compiling numba kernels on first use") == 1
    warm = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    assert "compiling" not in warm.stderr
    done = subprocess.run(LBF + ["warmup", "--methods", "nlm"], env=env, capture_output=True, text=True, check=True)
    assert "lbf warmup: nlm: already cached" in done.stderr


def test_compile_helper_switch_and_stage_wait(monkeypatch):
    """LBF_COMPILE_HELPER: 0 never, 1 with 2 cores, auto (the default) only with an idle core;
    wait_for blocks exactly while the helper is inside a stage."""
    import threading
    import time

    from lbf import _compile_helper as helper

    monkeypatch.setenv("LBF_COMPILE_HELPER", "0")
    assert not helper._wanted() and helper.start("lbf") is None
    monkeypatch.setattr(helper.os, "cpu_count", lambda: 2)
    for setting in ("auto", ""):  # "" / unset: the default, auto
        monkeypatch.setenv("LBF_COMPILE_HELPER", setting)
        monkeypatch.setattr(helper.os, "getloadavg", lambda: (0.4, 0.5, 0.6))
        assert helper._wanted()
        monkeypatch.setattr(helper.os, "getloadavg", lambda: (1.6, 1.0, 1.0))
        assert not helper._wanted()
    monkeypatch.delenv("LBF_COMPILE_HELPER")
    assert not helper._wanted()  # unset = auto, and the load leaves no core idle
    monkeypatch.setattr(helper.os, "cpu_count", lambda: 1)
    monkeypatch.setattr(helper.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert not helper._wanted()  # one core: never
    monkeypatch.undo()
    monkeypatch.setenv("LBF_COMPILE_HELPER", "1")
    assert helper._wanted() == ((os.cpu_count() or 1) >= 2)
    monkeypatch.setenv("LBF_COMPILE_HELPER", "1")
    assert helper.start("nlm") is None  # no helper part for this method
    monkeypatch.setattr(helper, "_started", object())
    monkeypatch.setattr(helper, "_running", True)
    monkeypatch.setattr(helper, "_stages", {"filter": "start", "secondary": "done"})
    t0 = time.perf_counter()
    helper.wait_for("secondary")  # already done: no wait
    helper.wait_for("output_spikes")  # not started by the helper: no wait
    assert time.perf_counter() - t0 < 0.1

    def finish():
        time.sleep(0.3)
        with helper._cond:
            helper._stages["filter"] = "done"
            helper._cond.notify_all()

    threading.Thread(target=finish).start()
    helper.wait_for("filter")
    assert time.perf_counter() - t0 >= 0.25 and helper._stages["filter"] == "done"


@pytest.mark.slow
def test_compile_helper_compiles_the_kernels_the_pipeline_calls(tmp_path):
    """On an empty cache the helper compiles its stages; a later lbf pipeline run then compiles none of them
    (same argument types), only the early stages' kernels."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "LBF_COMPILE_HELPER": "0"}
    for part, stages in (("filter", ["secondary", "filter", "output_spikes"]),  # lbf's and cbf's
                         ("select", ["secondary", "filter", "output_spikes", "selection"])):  # lbf-select's
        out = subprocess.run([sys.executable, "-m", "lbf._compile_helper", part], env=env, capture_output=True,
                             stdin=subprocess.DEVNULL, text=True, check=True).stdout.split("\n")
        assert [line for line in out if line] == [f"{w} {s}" for s in stages for w in ("start", "done")]
    code = """
from numba.core import event
names = []
class L(event.Listener):
    def on_start(self, ev): names.append(ev.data["dispatcher"].py_func.__name__)
    def on_end(self, ev): pass
event.register("numba:compile", L())
from lbf.methods import create_method
from lbf.synthetic import synthetic_buffers
b, _ = synthetic_buffers(24, 24, spp=4, seed=0)
create_method("cbf").denoise(b)
print(" ".join(names))
names.clear()
create_method("lbf-select", tile=0).denoise(b)
print(" ".join(names))
"""
    lines = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                           check=True).stdout.split("\n")
    compiled, compiled_select = set(lines[0].split()), set(lines[1].split())
    assert "_nlm" in compiled  # an early stage: not the helper's
    helped = {"_block_stats", "_mad16", "_group_mean", "_avg2", "_dilate3", "_filter_bilateral", "_filter_nlm", "_flag_neighbours_rows"}
    assert not compiled & helped
    # lbf-select then compiles its five-scale filter pass, not its estimates' and selector's kernels
    assert "_filter_bilateral" in compiled_select
    assert not compiled_select & {"sure_rows", "detail_rows", "descriptor_rows"}


def test_first_run_kernels_are_serial():
    """parallel=True multiplies numba's compile time (docs/benchmarks.md, "First-call compile time"): the
    kernels of lbf, cbf, sure, lwr, nlm and rpf are serial and run on threads through lbf._parallel."""
    from numba.core.registry import CPUDispatcher

    names = ["lbf.features._kernels", "lbf.features.prefilter", "lbf.features.secondary", "lbf.features.spikes",
             "lbf.features.variance", "lbf.filter.fast", "lbf.filter._selector_kernels", "lbf.baselines._common", "lbf.baselines.sure",
             "lbf.baselines.nlm", "lbf.baselines._lwr_kernels", "lbf.baselines._rpf_kernels"]
    parallel, checked = [], 0
    for name in names:
        for attr, obj in vars(importlib.import_module(name)).items():
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == name:
                checked += 1
                if obj.targetoptions.get("parallel"):
                    parallel.append(f"{name}.{attr}")
    assert checked >= 25
    assert not parallel, f"parallel=True kernels on the first-run path: {parallel}"
