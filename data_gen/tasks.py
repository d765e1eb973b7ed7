"""``lbf datagen``'s work as independent tasks for an lbf.executor.Executor (local pool or Ray).

A task is one noisy level of one scene, or a group of consecutive passes of one
scene's reference. It returns its result (PixelBuffers, or the reference's
float64 pass moments) to the driver, which validates it and writes the file
with the temporary-file-and-rename rule: workers never touch the dataset
folder, so no shared filesystem is needed. A reference's passes are merged on
the driver in pass order with the same arithmetic as a single-process render,
so a dataset is bit-identical whichever executor and grouping made it.

Tasks are pure functions of (config, scene index, item, passes): a task that
Ray retries after its worker died recomputes exactly the same result.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable

from lbf.config import config_to_dict
from lbf.executor import Executor, make_executor, threads_per_worker

#: (scene index, item, reference pass indices or None for a noisy level)
Task = tuple[int, "str | int", "tuple[int, ...] | None"]

_scene_cache: dict[str, Any] = {}


def worker_init(threads: int) -> None:
    """Once per worker process: pick the Mitsuba variant; ``threads`` > 0 sets Dr.Jit's thread count."""
    from lbf.datagen.mitsuba_setup import init_mitsuba

    init_mitsuba()
    if threads > 0:
        import drjit as dr

        dr.set_thread_count(threads)


def _scene(cfg_dict: dict[str, Any], index: int) -> tuple[Any, Any, Any]:
    """(spec, loaded mi.Scene, set_time or None) of scene ``index``; the last one is kept for the next task
    of the same scene. set_time is made once per load: it keeps the base pose of the loaded scene."""
    from lbf.datagen.datagen import _config_from_dict, scene_plan
    from lbf.datagen.mitsuba_setup import init_mitsuba
    from lbf.datagen.scenes import make_scene

    init_mitsuba()
    cfg = _config_from_dict(cfg_dict)
    key = json.dumps([cfg.content(), index], sort_keys=True)
    if key not in _scene_cache:
        _scene_cache.clear()
        _sid, family, seed = scene_plan(cfg, index)
        spec = make_scene(family, seed, cfg.width, cfg.height)
        scene = spec.load()  # no hash-ordered merging: the same pixels under any PYTHONHASHSEED
        _scene_cache[key] = (spec, scene, spec.make_set_time(scene))
    return _scene_cache[key]


def render_task(cfg_dict: dict[str, Any], index: int, item: str | int,
                passes: tuple[int, ...] | None) -> dict[str, Any]:
    """Render one task (worker side). Returns {"index", "item", "passes", "seconds", "seed", "params",
    "time_strata", "timed", "result"}: result is PixelBuffers for a noisy level, else a list of reference pass chunks."""
    from lbf.datagen import renderer
    from lbf.datagen.datagen import REFERENCE_ITEM, _config_from_dict, item_seed, scene_plan

    cfg = _config_from_dict(cfg_dict)
    sid, _family, seed = scene_plan(cfg, index)
    spec, scene, set_time = _scene(cfg_dict, index)
    rseed = item_seed(seed, item, cfg.noise_seed)
    t0 = time.perf_counter()
    if item == REFERENCE_ITEM and passes is None:  # rendered in rounds to an error target: one task, whole
        result: Any = renderer.render_reference_converged(
            scene, cfg.ref_spp, rseed, cfg.ref_target_error, cfg.ref_max_spp, eps=cfg.ref_error_epsilon,
            max_depth=cfg.max_depth, set_time=set_time, time_strata=spec.time_strata)
    elif item == REFERENCE_ITEM:
        result = renderer.render_reference_passes(scene, cfg.ref_spp, rseed, passes, max_depth=cfg.max_depth,
                                                       set_time=set_time, time_strata=spec.time_strata)
    elif cfg.adaptive is not None:  # an adaptively sampled level (lbf.datagen.adaptive); no records
        from lbf.datagen.adaptive import render_datagen_level

        result = render_datagen_level(scene, int(item), rseed, cfg.adaptive, max_depth=cfg.max_depth,
                                      set_time=set_time, time_strata=spec.time_strata)
    else:
        spp = int(item)
        result = renderer.render_buffers(scene, spp, rseed, max_depth=cfg.max_depth,
                                         record_samples=spp in cfg.record_spp, set_time=set_time,
                                         time_strata=spec.time_strata, progress=False)
    return {"index": index, "item": item, "passes": passes, "seconds": time.perf_counter() - t0, "seed": rseed,
            "params": spec.params, "time_strata": spec.time_strata, "timed": set_time is not None,
            "result": result}


def plan_tasks(cfg: Any, todo: list[tuple[int, list[str | int]]]) -> list[Task]:
    """Tasks for the pending items: per scene the reference's pass groups first, then each noisy level.

    A reference task holds consecutive passes adding up to about ``cfg.ref_task_spp`` samples
    (0: the whole reference in one task).
    """
    from lbf.datagen.datagen import REFERENCE_ITEM
    from lbf.datagen.renderer import DEFAULT_REF_PASS_SPP, reference_plan

    tasks: list[Task] = []
    for index, items in todo:
        for item in items:
            if item != REFERENCE_ITEM:
                tasks.append((index, item, None))
                continue
            if cfg.ref_target_error > 0:  # rounds depend on the error so far: the whole reference is one task
                tasks.append((index, item, None))
                continue
            # the pass count depends on the scene's time strata (motion): plan with the real ones
            strata, timed = _time_strata(cfg, index)
            n_pass = len(reference_plan(cfg.ref_spp, 0, pass_spp=DEFAULT_REF_PASS_SPP, time_strata=strata,
                                        timed=timed))
            per_task = n_pass if cfg.ref_task_spp <= 0 else max(1, cfg.ref_task_spp // DEFAULT_REF_PASS_SPP)
            for a in range(0, n_pass, per_task):
                tasks.append((index, item, tuple(range(a, min(n_pass, a + per_task)))))
    return tasks


def _time_strata(cfg: Any, index: int) -> tuple[int, bool]:
    """(time strata, has motion) of scene ``index``, without loading it."""
    from lbf.datagen.datagen import scene_plan
    from lbf.datagen.scenes import make_scene

    _sid, family, seed = scene_plan(cfg, index)
    spec = make_scene(family, seed, cfg.width, cfg.height)
    return int(spec.time_strata), bool(spec.motion)


def _check_buffers(cfg: Any, msg: dict[str, Any]) -> Any:
    from lbf.buffers import PixelBuffers

    buf, spp = msg["result"], int(msg["item"])
    if not isinstance(buf, PixelBuffers):
        raise ValueError(f"task result is {type(buf).__name__}, not PixelBuffers")
    if buf.spp != spp or (buf.height, buf.width) != (cfg.height, cfg.width):
        raise ValueError(f"task result is {buf.width}x{buf.height} at {buf.spp} spp, expected "
                         f"{cfg.width}x{cfg.height} at {spp} spp")
    if (spp in cfg.record_spp) != (buf.samples is not None):
        raise ValueError(f"task result at {spp} spp {'lacks' if buf.samples is None else 'has'} per-sample records")
    return buf


def _check_reference(cfg: Any, ref: Any) -> Any:
    from lbf.buffers import Reference
    from lbf.datagen.datagen import reference_fits

    if not isinstance(ref, Reference):
        raise ValueError(f"task result is {type(ref).__name__}, not Reference")
    if not reference_fits(cfg, ref):
        raise ValueError(f"task result is a {ref.mean.shape[1]}x{ref.mean.shape[0]} reference at {ref.spp} spp, "
                         f"expected {cfg.width}x{cfg.height} at {cfg.ref_spp}..{cfg.ref_max_spp} spp")
    return ref


def run_items(cfg: Any, todo: list[tuple[int, list[str | int]]], record: Callable[[dict[str, Any]], None],
              executor: Executor | None = None) -> None:
    """Render the pending items of ``todo`` on ``executor`` (default: from cfg.workers / cfg.ray_address).

    Each finished item is validated and written atomically here, then passed to
    ``record`` ({"index", "item", "seconds", "seed", "params", "time_strata"}).
    A noisy level that finishes before its scene's pending reference is written
    at once but recorded only after the reference (a scene enters the manifest
    with its reference).
    """
    from lbf import exr
    from lbf.dataset import REFERENCE_NAME, SCENES_DIR, buffer_filename
    from lbf.datagen.datagen import REFERENCE_ITEM, reference_info, scene_plan
    from lbf.datagen.renderer import merge_reference, reference_attributes, reference_strata

    tasks = plan_tasks(cfg, todo)
    if not tasks:
        return
    groups = {}  # index -> number of reference tasks
    for index, item, _p in tasks:
        if item == REFERENCE_ITEM:
            groups[index] = groups.get(index, 0) + 1
    ref_parts: dict[int, list[dict[str, Any]]] = {}
    waiting: dict[int, list[dict[str, Any]]] = {}  # noisy records of scenes whose reference is pending
    cfg_dict = config_to_dict(cfg)
    own = executor is None
    if own:
        threads = 0 if cfg.workers == 1 else threads_per_worker(cfg.workers)
        executor = make_executor(cfg.workers, cfg.ray_address or None, worker_init,
                                 (1 if cfg.ray_address else threads,))
    root = Path(cfg.out)
    try:
        for _k, msg in executor.as_completed(render_task, [(cfg_dict, *t) for t in tasks]):
            index, item = msg["index"], msg["item"]
            sid, family, scene_seed = scene_plan(cfg, index)
            folder = root / SCENES_DIR / sid
            attrs = {"scene_id": sid, "family": family, "scene_seed": scene_seed}
            if item != REFERENCE_ITEM:
                buf = _check_buffers(cfg, msg)
                buf = dataclasses.replace(buf, attributes={**buf.attributes, **attrs, "seed": msg["seed"]})
                folder.mkdir(parents=True, exist_ok=True)
                exr.write_buffers(folder / buffer_filename(int(item)), buf)
                if index in groups:  # its reference is still being rendered
                    waiting.setdefault(index, []).append(_summary(msg, msg["seconds"]))
                else:
                    record(_summary(msg, msg["seconds"]))
                continue
            parts = ref_parts.setdefault(index, [])
            parts.append(msg)
            if len(parts) < groups[index]:
                continue
            if msg["passes"] is None:  # a converged reference, whole
                ref = _check_reference(cfg, msg["result"])
                ref = dataclasses.replace(ref, attributes={**ref.attributes, **attrs})
            else:
                parts.sort(key=lambda m: m["passes"][0])
                chunks = [c for m in parts for c in m["result"]]
                strata = reference_strata(cfg.ref_spp, int(msg["time_strata"]), msg["timed"])
                n_pass = sum(len(m["passes"]) for m in parts)
                ref = merge_reference(cfg.width, cfg.height, cfg.ref_spp, chunks,
                                      {**reference_attributes(msg["seed"], cfg.max_depth, strata, n_pass), **attrs})
            folder.mkdir(parents=True, exist_ok=True)
            exr.write_reference(folder / REFERENCE_NAME, ref)
            del ref_parts[index], groups[index]
            record({**_summary(msg, sum(m["seconds"] for m in parts)), "reference": reference_info(cfg, ref)})
            for held in waiting.pop(index, []):
                record(held)
    finally:
        if own:
            executor.close()


def _summary(msg: dict[str, Any], seconds: float) -> dict[str, Any]:
    return {"index": msg["index"], "item": msg["item"], "seconds": round(float(seconds), 3), "seed": msg["seed"],
            "params": msg["params"], "time_strata": msg["time_strata"]}


# ----------------------------------------------------------------- lbf render: a long reference in pass tasks

def _user_scene(scene_path: str, render_cfg: dict[str, Any]) -> tuple[Any, int]:
    """(mi.Scene, max_depth) of a user's XML scene rewritten per the render config; cached per process."""
    from lbf.config import config_from_dict
    from lbf.datagen import integrator  # noqa: F401  (registers lbf_features before the scene loads)
    from lbf.datagen.mitsuba_setup import init_mitsuba
    from lbf.datagen.render_cli import RenderConfig, load_scene

    init_mitsuba()
    key = json.dumps([scene_path, render_cfg], sort_keys=True)
    if key not in _scene_cache:
        _scene_cache.clear()
        _scene_cache[key] = load_scene(Path(scene_path), config_from_dict(RenderConfig, render_cfg))
    return _scene_cache[key]


def reference_pass_task(scene_path: str, render_cfg: dict[str, Any], passes: tuple[int, ...]) -> list[Any]:
    """Worker side of ``lbf render``: the chunks of reference passes ``passes`` (see renderer.merge_reference)."""
    from lbf.datagen import renderer

    scene, max_depth = _user_scene(scene_path, render_cfg)
    return renderer.render_reference_passes(scene, render_cfg["ref_spp"], render_cfg["seed"] + 1, passes,
                                            max_depth=max_depth, pass_spp=render_cfg["ref_pass_spp"],
                                            sensor=render_cfg["sensor"])


def render_user_reference(scene_path: str | Path, cfg: Any, max_depth: int, width: int, height: int,
                          executor: Executor | None = None) -> Any:
    """``lbf render``'s reference with its passes as tasks (cfg.workers processes or cfg.ray_address);
    bit-identical to renderer.render_reference in one process. The scene file (and what it refers to)
    must be readable at the same path on every worker."""
    from lbf.datagen.renderer import merge_reference, reference_attributes, reference_plan

    plan = reference_plan(cfg.ref_spp, cfg.seed + 1, pass_spp=cfg.ref_pass_spp)
    per_task = max(1, cfg.ref_task_spp // cfg.ref_pass_spp) if cfg.ref_task_spp > 0 else len(plan)
    groups = [tuple(range(a, min(len(plan), a + per_task))) for a in range(0, len(plan), per_task)]
    path = str(Path(scene_path).resolve())
    rdict = config_to_dict(cfg)
    own = executor is None
    if own:
        executor = make_executor(cfg.workers, cfg.ray_address or None, worker_init,
                                 (1 if cfg.ray_address else threads_per_worker(cfg.workers),))
    try:
        parts = list(executor.map_ordered(reference_pass_task, [(path, rdict, g) for g in groups]))
    finally:
        if own:
            executor.close()
    chunks = [c for part in parts for c in part]
    return merge_reference(width, height, cfg.ref_spp, chunks,
                           reference_attributes(cfg.seed + 1, max_depth, 1, len(plan)))
