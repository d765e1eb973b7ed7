"""Compile part of a method's numba kernels in a second process while this one compiles the rest.

numba compiles on the calling thread, one kernel at a time (a process-wide lock), so a cold first
``lbf denoise`` uses one core. On a cold cache, :func:`start` launches
``python -m lbf._compile_helper PART`` once: that process runs the later stages of the method's
pipeline (for lbf and cbf: the secondary features, the filter and the output spike removal; for lbf-select
those and its error estimates and selector descriptors) on a
tiny synthetic input, which compiles their kernels into the shared on-disk cache
(NUMBA_CACHE_DIR, inherited) while the main process compiles the early stages (robust variance,
spike removal, NL-means prefilter). The helper reports on its stdout when it starts and ends
each stage; when the main process reaches a later stage it calls :func:`wait_for` first, which
waits while the helper is inside that stage (it started that compilation earlier, so it ends
sooner than a fresh one here), then numba finds the kernels in the cache and loads them. A stage
the helper has not reached yet the main process compiles itself, as without the helper, and tells
the helper (a line on its stdin) to skip it. numba writes cache files atomically, so two processes
compiling the same kernel would only waste work. The helper is stopped when the main process exits.

It can only help when a core is free: on an idle 2-core machine it brings a cold first
``lbf denoise --method lbf`` at 128² from about 15 s to 8-10 s wall, while on a busy one (load
average 4-16 on 2 cores) it made cold runs slower and used more CPU (docs/benchmarks.md,
"First-call compile time"). So the default, ``LBF_COMPILE_HELPER=auto`` (also when unset), starts
it only when there are at least 2 cores and the 1-minute load average leaves one idle;
``LBF_COMPILE_HELPER=1`` starts it whenever there are 2 cores, ``0``: never.
"""
from __future__ import annotations

import atexit
import os
import subprocess
import sys
import threading

import numpy as np

#: method -> the part of its kernels the helper compiles
PARTS: dict[str, str] = {"lbf": "filter", "lbf-select": "select", "cbf": "filter"}
_started: subprocess.Popen | None = None
_stages: dict[str, str] = {}   # stage -> "start" | "done", as the helper reported
_cond = threading.Condition()
_running = False               # the helper's stdout is still open


def _wanted() -> bool:
    setting = os.environ.get("LBF_COMPILE_HELPER") or "auto"
    cores = os.cpu_count() or 1
    if setting not in ("1", "auto") or cores < 2:
        return False
    if setting == "1":
        return True
    try:
        return os.getloadavg()[0] <= cores - 1
    except OSError:
        return False


def _read(proc: subprocess.Popen) -> None:
    """Reader thread: the helper's "start STAGE" / "done STAGE" lines into _stages."""
    global _running
    try:
        for line in proc.stdout:
            what, _, stage = line.strip().partition(" ")
            if what in ("start", "done") and stage:
                with _cond:
                    _stages[stage] = what
                    _cond.notify_all()
    finally:
        with _cond:
            _running = False
            _cond.notify_all()


def start(method: str | None) -> subprocess.Popen | None:
    """Launch the helper for ``method`` (once per process); None when it does not apply or is off."""
    global _started, _running
    part = PARTS.get(method or "")
    if part is None or _started is not None or not _wanted():
        return None
    try:
        proc = subprocess.Popen([sys.executable, "-m", "lbf._compile_helper", part], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    except OSError:
        return None
    _started, _running = proc, True
    threading.Thread(target=_read, args=(proc,), name="lbf-compile-helper", daemon=True).start()
    atexit.register(stop)
    return proc


def cache_is_cold(method: str | None) -> bool:
    """True when the on-disk cache has no entry at all for the method's filter kernel (a first run)."""
    if method not in PARTS:
        return False
    try:
        from lbf.filter.fast import _filter_bilateral

        return not os.path.exists(_filter_bilateral._cache._cache_file._index_path)
    except (ImportError, AttributeError):  # another numba's internals: rely on the compile event
        return False


def wait_for(stage: str) -> None:
    """Before running ``stage`` here: wait while the helper is compiling it (no-op without a helper)."""
    if _started is None:
        return
    with _cond:
        while _running and _stages.get(stage) == "start":
            _cond.wait()
        if not _running or stage in _stages:
            return
        _stages[stage] = "mine"
    try:  # not reached by the helper: compiled here, so the helper should skip it
        _started.stdin.write(f"skip {stage}\n")
        _started.stdin.flush()
    except (OSError, ValueError, AttributeError):
        pass


def stop() -> None:
    """End the helper if it still runs (its remaining kernels were compiled here meanwhile)."""
    proc = _started
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def compile_filter_part() -> None:
    """Run the stages after the prefilter once on tiny random inputs (the argument types real inputs have:
    every wrapper converts its arrays to C-contiguous float32 before calling its kernel)."""
    from lbf.features import _GSTART
    from lbf.features.secondary import secondary_planar
    from lbf.features.spikes import remove_output_spikes
    from lbf.filter.config import FilterConfig
    from lbf.filter.fast import apply_filter
    from lbf.filter_inputs import FEATURE_CHANNELS, FilterInputs

    rng = np.random.default_rng(0)
    h = w = 16
    nc = int(_GSTART[-1])
    m, v = rng.random((nc, h, w), dtype=np.float32), rng.random((nc, h, w), dtype=np.float32)
    if _stage("secondary"):
        secondary_planar(m, m, v, 8.0, _GSTART)
        _say("done secondary")

    def hwc(c: int) -> np.ndarray:
        return rng.random((h, w, c), dtype=np.float32) + np.float32(0.1)

    inputs = FilterInputs(color=hwc(3), color_var=hwc(3), features=hwc(FEATURE_CHANNELS),
                          feature_var=hwc(FEATURE_CHANNELS), secondary=hwc(36), spp=8)
    cfg = FilterConfig()
    if _stage("filter"):
        apply_filter(inputs, np.full((h, w, cfg.num_theta), 0.5, np.float32), cfg)
        _say("done filter")
    out = hwc(3)
    out[5, 5] = 100.0  # a spike, so the replacement kernel compiles too
    if _stage("output_spikes"):
        remove_output_spikes(out)
        _say("done output_spikes")


def compile_select_part() -> None:
    """compile_filter_part, then lbf-select's error estimates and selector descriptors (float32 inputs, as
    the method passes them)."""
    compile_filter_part()
    if _stage("selection"):
        from lbf.filter.selection import sure_errors
        from lbf.filter.selector import selector_features

        rng = np.random.default_rng(0)
        h = w = 16
        cands = rng.random((5, h, w, 3), dtype=np.float32) + np.float32(0.1)
        pixels = rng.random((h, w, 3), dtype=np.float32) + np.float32(0.1)
        weights = rng.random((5, h, w), dtype=np.float32) + np.float32(0.1)
        errors = sure_errors(cands, pixels, pixels, weights)
        selector_features(cands, errors, weights, pixels, 8.0)
        _say("done selection")


_skip: set[str] = set()  # in the helper: stages the main process compiles itself


def _listen() -> None:
    for line in sys.stdin:
        what, _, stage = line.strip().partition(" ")
        if what == "skip":
            _skip.add(stage)


def _stage(name: str) -> bool:
    """In the helper: announce stage ``name`` and return True, or False when the main process took it."""
    if name in _skip:
        return False
    _say(f"start {name}")
    return True


def _say(line: str) -> None:
    print(line, flush=True)


PART_FUNCTIONS = {"filter": compile_filter_part, "select": compile_select_part}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0] not in PART_FUNCTIONS:
        print(f"usage: python -m lbf._compile_helper {{{','.join(PART_FUNCTIONS)}}}", file=sys.stderr)
        return 2
    from lbf._parallel import set_num_threads

    set_num_threads(1)  # tiny input; the main process uses the cores
    threading.Thread(target=_listen, daemon=True).start()
    PART_FUNCTIONS[args[0]]()
    return 0


if __name__ == "__main__":
    sys.exit(main())
