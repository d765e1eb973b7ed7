"""``lbf evaluate --ray-address``: the method rows as independent tasks on an lbf.executor.Executor.

The driver reads each row's input buffers and sends them with the task; the
worker builds the method (once per process, warmed up on a crop so JIT
compilation stays out of the time), denoises and returns the image and its wall
time; the driver checks the image, writes the cached output with the usual
temporary-file-and-rename rule and scores it against the reference. Workers
need lbf and the methods' packages, not the dataset or the report folder; the
``--model`` file is sent as bytes and kept in a worker-local temporary file.
Rows whose output is already cached for these very inputs (its ``inputs_sha256``
header equals the row's input digest) are scored here without a task. As in a
local run, only a method's own failure (construction, an exception, a bad
output) or an unreadable input is a failed row; writing an output (a full disk)
is not guarded and stops the run. Wall times are those of the worker's machine
(see docs/cluster.md).
"""
from __future__ import annotations

import hashlib
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from lbf.buffers import BufferError
from lbf.dataset import SceneEntry
from lbf.evaluate.config import EvaluateConfig
from lbf.evaluate.results import FAILED, OK, SKIPPED, ResultRow
from lbf.evaluate.runner import (WARMUP_SIZE, _cached_output, _check_output, _error_text, output_path, render_time,
                                 score)
from lbf.exr import read_buffers, read_reference, samples_path, write_rgb

_methods: dict[tuple[str, str], Any] = {}


def _model_file(blob: bytes) -> str:
    """A worker-local copy of the model bytes (one file per content digest)."""
    digest = hashlib.sha256(blob).hexdigest()[:20]
    path = Path(tempfile.gettempdir()) / f"lbf-model-{digest}.onnx"
    if not path.exists() or path.stat().st_size != len(blob):
        from lbf.fsutil import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_bytes(blob)
    return str(path)


def denoise_task(name: str, model_blob: bytes | None, buffers: Any, warmup: bool) -> dict[str, Any]:
    """Worker side: {"image": (H, W, 3) float32, "wall": seconds} or {"error": one line}."""
    from lbf.methods import create_method

    key = (name, hashlib.sha256(model_blob).hexdigest() if model_blob else "")
    if key not in _methods:
        try:
            options = {"model": _model_file(model_blob)} if model_blob else {}
            method = create_method(name, **options)
            if warmup:
                n = WARMUP_SIZE
                try:
                    method.denoise(buffers.crop(0, min(n, buffers.height), 0, min(n, buffers.width)))
                except Exception:  # noqa: BLE001 - the timed run below reports the error
                    pass
            _methods[key] = method
        except Exception as exc:  # noqa: BLE001 - ImportError, missing model...: that row's failure
            _methods[key] = f"could not create method: {_error_text(exc)}"
    method = _methods[key]
    if isinstance(method, str):
        return {"error": method}
    try:
        t0 = time.perf_counter()
        image = method.denoise(buffers)
        wall = time.perf_counter() - t0
        return {"image": np.asarray(image, np.float32), "wall": wall}
    except Exception as exc:  # noqa: BLE001
        return {"error": _error_text(exc)}


def run_rows(cfg: EvaluateConfig, tasks: list[tuple[SceneEntry, int, str]], say: Callable[[str], None],
             digest: Callable[[SceneEntry, int, str], str], executor: Any = None) -> Iterator[ResultRow]:
    """Compute the rows of ``tasks`` (no equal-time rows) on ``executor`` (default: Ray at cfg.ray_address);
    yields each finished ResultRow (cached ones first, then in completion order) with its ``input_sha256``
    (``digest(scene, spp, name)``, as the runner's row digest) set; the caller sets ``dataset``."""
    from lbf.executor import make_executor

    out = Path(cfg.out)
    blob = Path(cfg.model).read_bytes() if cfg.model and Path(cfg.model).exists() else None
    paths = cfg.named_models()  # --models rows: the lbf method with their own model bytes
    named = {n: Path(p).read_bytes() if Path(p).is_file() else None for n, p in paths.items()}
    refs: dict[str, Any] = {}

    def reference(scene: SceneEntry) -> Any:
        if scene.id not in refs:
            try:
                refs[scene.id] = read_reference(scene.reference_path)
            except BufferError as exc:
                refs[scene.id] = exc
        if isinstance(refs[scene.id], BufferError):
            raise refs[scene.id]
        return refs[scene.id]

    def new_row(scene: SceneEntry, spp: int, name: str) -> ResultRow:
        return ResultRow(scene.id, scene.family, spp, name, FAILED, render_time_s=render_time(scene, spp),
                         input_spp=spp, input_sha256=digest(scene, spp, name))

    def finish(row: ResultRow, ref: Any, image: np.ndarray, wall: float) -> ResultRow:
        row.relmse, row.psnr, row.ssim = score(image, ref.mean, cfg.border)  # --border was checked up front
        row.time_s, row.status = wall, OK
        return row

    remote: list[tuple[SceneEntry, int, str]] = []
    for scene, spp, name in tasks:
        got = _cached_output(output_path(out, scene.id, spp, name), digest(scene, spp, name))
        if got is None:
            remote.append((scene, spp, name))
            continue
        row = new_row(scene, spp, name)
        try:
            ref = reference(scene)
        except BufferError as exc:  # an unreadable reference is that row's failure
            row.error = _error_text(exc)
            yield row
            continue
        row.note = "output reused from the cache"
        yield finish(row, ref, *got)

    from lbf.methods import MODEL_METHODS, method_class

    def needs_samples(name: str) -> bool:
        try:
            return bool(method_class(name).needs_samples)
        except Exception:  # noqa: BLE001 - unknown method: the worker reports it
            return False

    ready: list[tuple[SceneEntry, int, str]] = []
    for scene, spp, name in remote:
        if needs_samples(name) and not samples_path(scene.buffer_path(spp)).exists():
            row = new_row(scene, spp, name)
            row.status = SKIPPED
            row.note = f"no per-sample records at {spp} spp in the dataset ({name} needs them)"
            yield row
        else:
            ready.append((scene, spp, name))
    if not ready:
        return

    failed_input: dict[int, str] = {}

    def args() -> Iterator[tuple]:
        for k, (scene, spp, name) in enumerate(ready):
            try:
                bufs = read_buffers(scene.buffer_path(spp), load_samples=needs_samples(name))
                ref = reference(scene)
                if bufs.color.shape != ref.mean.shape:
                    raise BufferError(f"{scene.buffer_path(spp)}: image {bufs.color.shape} differs from the "
                                      f"reference {ref.mean.shape}")
            except Exception as exc:  # noqa: BLE001 - that row's failure; the task gets no input
                failed_input[k] = _error_text(exc)
                bufs = None
            if name in named:
                if named[name] is None:
                    failed_input[k] = f"could not create method: model file not found: {paths[name]}"
                    bufs = None
                yield ("lbf", named[name], bufs, cfg.warmup)
            else:  # --model is for the network methods only: the others take no model option
                yield (name, blob if name in MODEL_METHODS else None, bufs, cfg.warmup)

    own = executor is None
    if own:
        executor = make_executor(1, cfg.ray_address)
    try:
        for k, result in executor.as_completed(_guarded_task, args()):
            scene, spp, name = ready[k]
            row = new_row(scene, spp, name)
            if k in failed_input:
                row.error = failed_input[k]
            elif "error" in result:
                row.error = result["error"]
            else:
                try:  # a bad output is the method's failure
                    h, w = result["shape"]
                    image = _check_output(result["image"], int(h), int(w))
                    wall = float(result["wall"])
                except Exception as exc:  # noqa: BLE001
                    row.error = _error_text(exc)
                else:  # writing is not guarded (a full disk stops the run, as in a local run)
                    write_rgb(output_path(out, scene.id, spp, name), image,
                              {"wall_time_s": wall, "method": name, "scene_id": scene.id, "spp": spp,
                               "inputs_sha256": row.input_sha256})
                    finish(row, reference(scene), image, wall)  # read (and checked) when the input was sent
            yield row
    finally:
        if own:
            executor.close()


def _guarded_task(name: str, blob: bytes | None, buffers: Any, warmup: bool) -> dict[str, Any]:
    """denoise_task plus the input's (H, W) for the driver's check; no input (unreadable): no work."""
    if buffers is None:
        return {"error": "no input"}
    result = denoise_task(name, blob, buffers, warmup)
    if "image" in result:
        result["shape"] = (buffers.height, buffers.width)
    return result


__all__ = ["run_rows", "denoise_task"]
