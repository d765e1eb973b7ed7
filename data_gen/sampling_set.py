"""Inputs for comparing sampling strategies: one small dataset, one entry per (scene, strategy).

``lbf evaluate --sampling uniform threshold lbf sure ...`` renders, for every scene (the user's
Mitsuba XML files, or the scenes of an ``lbf datagen`` dataset, rebuilt from its manifest) and
every mean budget, the buffers of each strategy with the same render seed, and writes them as a
dataset the ordinary evaluation runs on::

    OUT/inputs/manifest.json
    OUT/inputs/scenes/<scene>~<strategy>/spp0008.exr     # mean budget 8 (adaptive: per-pixel spp)
    OUT/inputs/scenes/<scene>~uniform/spp0012.exr        # a uniform render at an equal-time count
    OUT/inputs/scenes/<scene>~<strategy>/reference.exr   # the scene's reference (copied)

Equal time: a strategy's time at budget b is its render time plus the intermediate
reconstructions and estimates (lbf.datagen.adaptive.AdaptiveResult). Uniform sampling at b costs
T_u(b); with c = T_u(b) / b seconds per sample and image, the same time buys
n = b + 2 * floor((T - T_u(b)) / (2c)) uniform samples (even, >= b), rendered as an extra level
of the ``~uniform`` entry. The manifest's ``sampling`` block records every number.
"""
from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from lbf.dataset import Manifest, SceneEntry, buffer_filename, load_manifest, save_manifest

#: Separates the scene id from the strategy in an entry id.
SEP = "~"
UNIFORM = "uniform"


@dataclass
class SourceScene:
    """A scene to render: ``load()`` -> (mi.Scene, set_time or None, time strata, max_depth)."""

    id: str
    family: str
    seed: int
    load: Callable[[], tuple[Any, Any, int, int]]
    reference: Path | None = None  # an existing reference (datagen dataset), else rendered


def xml_scenes(paths: tuple[str, ...], res: tuple[int, ...] | None) -> list[SourceScene]:
    """The user's Mitsuba XML scenes (``res`` = (W, H) overrides the film)."""
    from lbf.datagen.render_cli import RenderConfig, load_scene

    from lbf.errors import UsageError

    stems = [Path(p).stem for p in paths]
    twice = sorted({s for s in stems if stems.count(s) > 1})
    if twice:
        raise UsageError(f"--xml: two scene files named {', '.join(twice)} (scenes are told apart by file name)")
    out = []
    for p in paths:
        path = Path(p)

        def load(path: Path = path) -> tuple[Any, Any, int, int]:
            scene, max_depth = load_scene(path, RenderConfig(out="unused.exr", res=tuple(res) if res else None))
            return scene, None, 1, int(max_depth)

        out.append(SourceScene(path.stem, "xml", 0, load))
    return out


def dataset_scenes(root: str | Path, scene_ids: tuple[str, ...] | None = None) -> list[SourceScene]:
    """The scenes of an ``lbf datagen`` dataset, rebuilt from its manifest (family, seed, size)."""
    from lbf.datagen.datagen import _config_from_dict
    from lbf.datagen.scenes import make_scene

    manifest = load_manifest(root)
    cfg = _config_from_dict(manifest.config)
    out = []
    for s in manifest.scenes:
        if scene_ids is not None and s.id not in scene_ids:
            continue

        def load(s: SceneEntry = s) -> tuple[Any, Any, int, int]:
            spec = make_scene(s.family, s.seed, cfg.width, cfg.height)
            scene = spec.load()
            return scene, spec.make_set_time(scene), spec.time_strata, int(cfg.max_depth)

        out.append(SourceScene(s.id, s.family, s.seed, load, s.reference_path if s.reference_path.exists() else None))
    return out


def equal_time_spp(budget: int, uniform_seconds: float, strategy_seconds: float) -> int:
    """Even uniform count that strategy_seconds buy, given uniform_seconds for ``budget`` spp (>= budget)."""
    if not uniform_seconds > 0 or not math.isfinite(strategy_seconds):
        return int(budget)
    per_spp = uniform_seconds / budget
    extra = max(0.0, strategy_seconds - uniform_seconds) / per_spp
    return int(budget) + 2 * int(math.floor(extra / 2.0))


def entry_id(scene_id: str, strategy: str) -> str:
    return f"{scene_id}{SEP}{strategy}"


def build_sampling_dataset(root: str | Path, scenes: list[SourceScene], strategies: tuple[str, ...],
                           budgets: tuple[int, ...], *, initial_spp: int, iterations: int, ref_spp: int,
                           seed: int, estimators: dict[str, Any] | None = None,
                           log: Callable[[str], None] = lambda m: None) -> Manifest:
    """Render (or keep, when already complete for these settings) the inputs; return the manifest.

    strategies: lbf.sampling strategy names (``uniform`` is always rendered); budgets: mean spp,
    each above ``initial_spp``. Raises UsageError on bad budgets or strategies.
    """
    from lbf import exr, sampling
    from lbf.datagen.adaptive import render_adaptive
    from lbf.datagen.mitsuba_setup import init_mitsuba
    from lbf.datagen.renderer import render_buffers, render_reference
    from lbf.methods import create_method

    strategies = tuple(dict.fromkeys((UNIFORM,) + tuple(strategies)))
    for s in strategies:
        sampling.check_strategy(s)
    for b in budgets:
        sampling.check_adaptive_budget(int(b), int(initial_spp), int(iterations))
    settings = {"strategies": list(strategies), "budgets": sorted(int(b) for b in budgets),
                "initial_spp": int(initial_spp), "iterations": int(iterations), "ref_spp": int(ref_spp),
                "seed": int(seed)}
    root = Path(root)
    old = None
    if (root / "manifest.json").exists():
        old = load_manifest(root)
        if old.extra.get("sampling", {}).get("settings") != settings:
            old = None  # other settings: render everything again
    done = dict(old.extra["sampling"]["scenes"]) if old else {}
    entries = {e.id: e for e in old.scenes} if old else {}
    init_mitsuba()
    import lbf.datagen.integrator  # noqa: F401  (registers the LBF integrator)

    estimators = dict(estimators or {})
    for s in strategies:
        if s not in sampling.STRATEGIES and s not in estimators:
            estimators[s] = create_method(s)
    manifest = Manifest(root, [], {"sampling": settings}, {}, {})

    def save() -> None:
        manifest.scenes = [entries[k] for k in sorted(entries)]
        manifest.extra = {"sampling": {"settings": settings, "scenes": done}}
        save_manifest(manifest)

    root.mkdir(parents=True, exist_ok=True)
    for src in scenes:
        if src.id in done and all(entry_id(src.id, s) in entries for s in strategies):
            log(f"{src.id}: inputs already rendered")
            continue
        scene, set_time, strata, max_depth = src.load()
        kw = dict(max_depth=max_depth, set_time=set_time, time_strata=strata)
        ref_dir = root / "scenes" / entry_id(src.id, UNIFORM)
        ref_dir.mkdir(parents=True, exist_ok=True)
        ref_path = ref_dir / "reference.exr"
        t0 = time.perf_counter()
        if src.reference is not None:
            shutil.copyfile(src.reference, ref_path)
            ref_spp_used = int(exr.read_reference(ref_path).spp)
        else:
            exr.write_reference(ref_path, render_reference(scene, int(ref_spp), seed + 1, progress=False, **kw))
            ref_spp_used = int(ref_spp)
        t_ref = time.perf_counter() - t0
        # warm-up of both render paths and of every estimate: compilation stays out of the timings
        render_buffers(scene, 2, seed + 99, **kw)
        warm = render_adaptive(scene, 4, seed + 99, strategy=UNIFORM, initial_spp=2, **kw).buffers
        for m in estimators.values():
            m.error_estimate(warm)
        info: dict[str, Any] = {"family": src.family, "budgets": {}}
        files: dict[str, dict[int, tuple[Any, float]]] = {s: {} for s in strategies}
        for b in sorted(int(v) for v in budgets):
            t0 = time.perf_counter()
            files[UNIFORM][b] = (render_buffers(scene, b, seed, **kw), time.perf_counter() - t0)
            t_u = files[UNIFORM][b][1]
            per = {UNIFORM: {"render_s": t_u, "estimate_s": 0.0, "time_s": t_u, "equal_time_spp": b}}
            for s in strategies:
                if s == UNIFORM:
                    continue
                res = render_adaptive(scene, b, seed, strategy=s, initial_spp=initial_spp, iterations=iterations,
                                      method=estimators.get(s), **kw)
                total = res.render_seconds + res.estimate_seconds
                files[s][b] = (res.buffers, total)
                n = equal_time_spp(b, t_u, total)
                per[s] = {"render_s": res.render_seconds, "estimate_s": res.estimate_seconds, "time_s": total,
                          "equal_time_spp": n}
                if n not in files[UNIFORM]:
                    t0 = time.perf_counter()
                    files[UNIFORM][n] = (render_buffers(scene, n, seed, **kw), time.perf_counter() - t0)
                log(f"{src.id} @ {b} spp: {s} {total:.2f} s (render {res.render_seconds:.2f} + estimates "
                    f"{res.estimate_seconds:.2f}); uniform {b} spp {t_u:.2f} s; equal time = uniform {n} spp")
            info["budgets"][str(b)] = per
        for s in strategies:
            folder = root / "scenes" / entry_id(src.id, s)
            folder.mkdir(parents=True, exist_ok=True)
            if s != UNIFORM:
                shutil.copyfile(ref_path, folder / "reference.exr")
            for level, (bufs, seconds) in files[s].items():
                exr.write_buffers(folder / buffer_filename(level), bufs)
            entries[entry_id(src.id, s)] = SceneEntry(
                entry_id(src.id, s), src.family, src.seed, {"scene": src.id, "strategy": s},
                sorted(files[s]), ref_spp_used, {f"spp{k}": v[1] for k, v in files[s].items()} | {"reference": t_ref},
                root)
        done[src.id] = info
        save()
    save()
    return load_manifest(root)
