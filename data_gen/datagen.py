"""``lbf datagen``: render a randomised procedural dataset (noisy buffers at several spp + references).

Scene i gets family ``families[i % len(families)]`` and a seed derived from
``--seed`` and i, so a dataset is reproducible and its scenes do not depend on
``--workers``. Layout: see lbf/dataset.py. Per scene, the reference is
rendered first, then the noisy levels in ascending spp; a scene appears in the
manifest once its reference exists and lists only the levels that exist.

Resumable: every file is written atomically and the manifest is rewritten
(atomically) after each item. A rerun validates each expected file with the
lbf.exr readers, skips the good ones, re-renders missing or corrupt ones,
removes the temporary files a killed run left (only names that lbf.fsutil's
atomic writes make for this layout's files), and refuses to touch a folder made
with a different configuration.

Reproducible: the same command and seed give bit-identical files whatever the
hash seed (PYTHONHASHSEED), worker count or load: scenes are loaded with
``SceneSpec.load`` (no hash-ordered object merging) and seeds come from
``numpy.random.SeedSequence``.

Errors a user can cause (bad flags, a foreign or mismatched folder, a full disk)
are LbfError subclasses; lbf.cli reports them in one line with exit code 2.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import numpy as np

from lbf.datagen.scenes import FAMILIES, TRAIN_FAMILIES, make_scene
from lbf import __version__
from lbf.buffers import BufferError, validate_spp
from lbf.config import add_config_arguments, check_same_config, config_from_args, config_to_dict
from lbf.dataset import (MANIFEST_NAME, REFERENCE_NAME, SCENES_DIR, DatasetError, Manifest, SceneEntry,
                         buffer_filename, load_manifest, save_manifest)
from lbf.errors import LbfError, UsageError
from lbf.exr import samples_path
from lbf.fsutil import check_result_folder, is_temporary_of

#: Config fields that may differ between a run and its resumption (they do not change the data).
RESUMABLE_FIELDS = ("out", "workers", "progress", "ray_address", "ref_task_spp")

#: Fields added after datasets were first made: a manifest without them was made with these values.
NEW_FIELD_DEFAULTS = {"ref_target_error": 0.0, "ref_max_spp": 16384, "ref_error_epsilon": 0.01,
                      "references_from": "", "noise_seed": 0}

#: Config fields that define a scene and its reference: a dataset whose references another one reuses
#: (--references-from) must have the same values.
REFERENCE_FIELDS = ("seed", "families", "res", "max_depth", "ref_spp", "ref_target_error", "ref_max_spp",
                    "ref_error_epsilon")

REFERENCE_ITEM = "reference"
#: Lock file in the dataset folder while a datagen process writes it.
LOCK_NAME = ".datagen.lock"


def _h(text: str, **extra: Any) -> dict[str, Any]:
    return {"help": text, **extra}


@dataclass(frozen=True)
class DatagenConfig:
    """Everything that defines a procedural dataset; saved in the manifest as ``config``."""

    out: str = field(default="data/train", metadata=_h("output dataset folder (rerun to resume)"))
    scenes: int = field(default=32, metadata=_h("number of scenes"))
    spp: tuple[int, ...] = field(default=(4, 8, 16, 32, 64),
                                 metadata=_h("noisy spp levels to render per scene (even integers >= 2)"))
    ref_spp: int = field(default=1024, metadata=_h(
        "samples per pixel of the reference (with --ref-target-error: of its first round)"))
    ref_target_error: float = field(default=0.0, metadata=_h(
        "render each reference in rounds until the mean over pixels of its per-pixel relative standard error "
        "(from its own variance, see docs/datagen.md) is at most this, e.g. 0.01; 0: exactly --ref-spp"))
    ref_max_spp: int = field(default=16384, metadata=_h(
        "cap on a reference's samples per pixel with --ref-target-error (a reference that cannot reach the "
        "target stops here)"))
    ref_error_epsilon: float = field(default=0.01, metadata=_h(
        "epsilon of the relative standard error (as in relMSE: sqrt(var / (mean^2 + eps)))"))
    res: tuple[int, ...] = field(default=(128, 128), metadata=_h("image width and height in pixels"))
    seed: int = field(default=0, metadata=_h("dataset seed; scene i's seed is derived from it and i"))
    workers: int = field(default=1, metadata=_h("parallel render processes (each uses cores/workers threads)"))
    families: tuple[str, ...] = field(default=TRAIN_FAMILIES, metadata=_h(
        "scene families, assigned round-robin (default: every family but the held-out ones, "
        "lbf.datagen.scenes.HELDOUT_FAMILIES)", choices=FAMILIES))
    samples_spp: tuple[int, ...] = field(default=(8,), metadata=_h(
        "spp levels that also record per-sample data for RPF (a subset of --spp; 0 for none; "
        "when not given: 8 if 8 is among --spp, else none)"))
    max_depth: int = field(default=8, metadata=_h("maximum path depth"))
    adaptive: Optional[str] = field(default=None, metadata=_h(
        "render every noisy level adaptively with this strategy (lbf.sampling: uniform, threshold, lbf, sure, "
        "...): the level is the mean budget, half of it the uniform first pass, one iteration"))
    references_from: str = field(default="", metadata=_h(
        "copy each scene's reference from this dataset folder (made by 'lbf datagen' with the same --seed, "
        "--families, --res, --max-depth and reference flags) instead of rendering it, and render only the noisy "
        "levels, e.g. adaptively sampled levels of an existing dataset's scenes (docs/datagen.md); "
        "'': render the references"))
    noise_seed: int = field(default=0, metadata=_h(
        "extra key of the noisy levels' render seeds (not the references'): 0 is the usual realisation; "
        "another value renders another, independent noise realisation of the same scenes, e.g. with "
        "--references-from: more inputs per reference, or a second realisation for the cross-validated "
        "oracle (python -m lbf.train.oracle --second-input)"))
    progress: bool = field(default=True, metadata=_h("show a progress bar over items"))
    ray_address: str = field(default="", metadata=_h(
        "render on the Ray cluster at this address (host:port of the head, or 'auto'); every (scene, spp "
        "level) and reference pass group is a Ray task, the results are written here (see docs/cluster.md); "
        "--workers is then unused"))
    ref_task_spp: int = field(default=256, metadata=_h(
        "samples per pixel of a reference task (whole 128-spp passes; 0: one task per reference); "
        "does not change the data"))

    def validate(self) -> None:
        """Raise UsageError with a one-line message for any bad field."""
        if self.scenes < 1:
            raise UsageError(f"--scenes must be >= 1, got {self.scenes}")
        if not self.spp:
            raise UsageError("--spp needs at least one level")
        for s in self.spp:
            try:
                validate_spp(s, "--spp")
            except BufferError as exc:
                raise UsageError(str(exc)) from None
        if len(set(self.spp)) != len(self.spp):
            raise UsageError(f"--spp has repeated levels: {' '.join(map(str, self.spp))}")
        if self.ref_spp < 2:
            raise UsageError(f"--ref-spp must be >= 2, got {self.ref_spp}")
        if len(self.res) != 2 or min(self.res) < 1:
            raise UsageError(f"--res takes a width and a height >= 1, got {' '.join(map(str, self.res))}")
        if self.workers < 1:
            raise UsageError(f"--workers must be >= 1, got {self.workers}")
        if not self.families:
            raise UsageError("--families needs at least one family")
        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown:
            raise UsageError(f"unknown families {', '.join(unknown)}; known: {', '.join(FAMILIES)}")
        extra = [s for s in self.samples_spp if s != 0 and s not in self.spp]
        if extra:
            raise UsageError(f"--samples-spp {' '.join(map(str, extra))} not among --spp {' '.join(map(str, self.spp))}")
        if self.max_depth < 1:
            raise UsageError(f"--max-depth must be >= 1, got {self.max_depth}")
        if not self.ref_target_error >= 0 or self.ref_target_error == float("inf"):
            raise UsageError(f"--ref-target-error must be >= 0 (0: off), got {self.ref_target_error}")
        if self.ref_target_error > 0 and self.ref_max_spp < self.ref_spp:
            raise UsageError(f"--ref-max-spp {self.ref_max_spp} is below --ref-spp {self.ref_spp}")
        if not self.ref_error_epsilon > 0:
            raise UsageError(f"--ref-error-epsilon must be > 0, got {self.ref_error_epsilon}")
        if self.noise_seed < 0:
            raise UsageError(f"--noise-seed must be >= 0, got {self.noise_seed}")
        if self.ref_task_spp < 0:
            raise UsageError(f"--ref-task-spp must be >= 0, got {self.ref_task_spp}")
        if self.references_from and Path(self.references_from).resolve() == Path(self.out).resolve():
            raise UsageError(f"--references-from {self.references_from} is the --out folder itself")
        if self.adaptive is not None:
            from lbf.datagen.adaptive import check_datagen_adaptive

            check_datagen_adaptive(self.adaptive, self.spp, self.record_spp)

    @property
    def width(self) -> int:
        return int(self.res[0])

    @property
    def height(self) -> int:
        return int(self.res[1])

    @property
    def record_spp(self) -> tuple[int, ...]:
        return tuple(s for s in self.samples_spp if s != 0)

    def content(self) -> dict[str, Any]:
        """The fields that define the data (everything but RESUMABLE_FIELDS), JSON-able."""
        d = config_to_dict(self)
        return {k: v for k, v in d.items() if k not in RESUMABLE_FIELDS}


class DatagenError(LbfError, RuntimeError):
    """A dataset folder cannot be (re)generated: config mismatch, foreign folder, render failure."""


# ----------------------------------------------------------------- seeds and plan

def _derive(*keys: int) -> int:
    """A 31-bit seed from integer keys (SeedSequence: well mixed, platform independent)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0] & 0x7FFFFFFF)


def scene_seed(dataset_seed: int, index: int) -> int:
    return _derive(dataset_seed, index)


def item_seed(seed: int, item: str | int, noise_seed: int = 0) -> int:
    """Render seed of one item: the reference and each spp level draw independent samples; a nonzero
    ``noise_seed`` gives the noisy levels another independent realisation (the reference keeps its seed)."""
    if item == REFERENCE_ITEM:
        return _derive(seed, 1, 0)
    return _derive(seed, 1, int(item)) if int(noise_seed) == 0 else _derive(seed, 1, int(item), int(noise_seed))


def scene_plan(cfg: DatagenConfig, index: int) -> tuple[str, str, int]:
    """(scene id, family, scene seed) of scene ``index``."""
    family = cfg.families[index % len(cfg.families)]
    return f"{index:04d}_{family}", family, scene_seed(cfg.seed, index)


def item_key(item: str | int) -> str:
    """Manifest timing key of an item: 'reference' or 'spp8'."""
    return REFERENCE_ITEM if item == REFERENCE_ITEM else f"spp{int(item)}"


# ----------------------------------------------------------------- validation of existing files

def item_is_valid(cfg: DatagenConfig, folder: Path, item: str | int) -> bool:
    """True if the item's file(s) exist, read back through lbf.exr, and match the config."""
    from lbf import exr

    try:
        if item == REFERENCE_ITEM:
            ref = exr.read_reference(folder / REFERENCE_NAME)
            return reference_fits(cfg, ref)
        spp = int(item)
        buf = exr.read_buffers(folder / buffer_filename(spp), load_samples=spp in cfg.record_spp)
        return buf.spp == spp and (buf.height, buf.width) == (cfg.height, cfg.width)
    except (BufferError, OSError):  # unreadable, truncated, wrong channels: render it again
        return False


def reference_fits(cfg: DatagenConfig, ref: Any) -> bool:
    """True if a Reference read back has the size and sample count (or error target) ``cfg`` asks for."""
    if ref.mean.shape[:2] != (cfg.height, cfg.width):
        return False
    if cfg.ref_target_error <= 0:
        return ref.spp == cfg.ref_spp and "ref_target_error" not in ref.attributes
    try:
        target = float(ref.attributes.get("ref_target_error", "nan"))
    except (TypeError, ValueError):
        return False
    # the header stores a 32-bit float
    return math.isclose(target, cfg.ref_target_error, rel_tol=1e-6) and cfg.ref_spp <= ref.spp <= cfg.ref_max_spp


def reference_info(cfg: DatagenConfig, ref: Any) -> dict[str, Any]:
    """The manifest's ``reference`` entry of a scene (lbf.dataset): spp reached, relative standard error
    (mean / p95 / max over pixels, epsilon ``cfg.ref_error_epsilon``), and target and rounds if converged."""
    from lbf.stats import error_summary, relative_std_error

    err = error_summary(relative_std_error(ref.mean, ref.var, cfg.ref_error_epsilon))
    info: dict[str, Any] = {"spp": int(ref.spp), "rel_error_mean": round(err["mean"], 6),
                            "rel_error_p95": round(err["p95"], 6), "rel_error_max": round(err["max"], 6),
                            "error_epsilon": float(cfg.ref_error_epsilon)}
    if cfg.ref_target_error > 0:
        info["target"] = float(cfg.ref_target_error)
        info["reached"] = bool(err["mean"] <= cfg.ref_target_error)
        for key in ("ref_rounds", "ref_round_spp"):
            if key in ref.attributes:
                info[key[4:]] = ref.attributes[key]
    return info


# ----------------------------------------------------------------- references of another dataset

def open_reference_source(cfg: DatagenConfig) -> Manifest | None:
    """The manifest of ``cfg.references_from`` (None when unset), checked to define the same scenes and
    references as ``cfg`` (REFERENCE_FIELDS); DatagenError names the first difference."""
    if not cfg.references_from:
        return None
    src = Path(cfg.references_from)
    try:
        manifest = load_manifest(src)
    except DatasetError as exc:
        raise DatagenError(f"--references-from: {exc}") from None
    saved = {**NEW_FIELD_DEFAULTS, **manifest.config}
    mine = config_to_dict(cfg)
    for key in REFERENCE_FIELDS:
        if saved.get(key) != mine[key]:
            raise DatagenError(f"--references-from {src}: its --{key.replace('_', '-')} is {saved.get(key)!r}, "
                               f"this run's is {mine[key]!r} (its references are other scenes or settings)")
    return manifest


def copy_reference(cfg: DatagenConfig, source: Manifest, index: int, folder: Path) -> SceneEntry:
    """Copy scene ``index``'s reference file from ``source`` into ``folder`` (temporary file + rename);
    returns the source's scene entry. DatagenError if the source has no fitting reference for it."""
    from lbf import exr
    from lbf.fsutil import atomic_path

    sid, _family, seed = scene_plan(cfg, index)
    entry = next((e for e in source.scenes if e.id == sid), None)
    if entry is None or entry.seed != seed:
        raise DatagenError(f"--references-from {source.root}: no scene {sid} with seed {seed} in its manifest")
    try:
        ok = reference_fits(cfg, exr.read_reference(entry.reference_path))
    except (BufferError, OSError):
        ok = False
    if not ok:
        raise DatagenError(f"--references-from {source.root}: {entry.reference_path} is missing, unreadable or "
                           "does not fit this config")
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / REFERENCE_NAME, suffix=".exr") as tmp:
        Path(tmp).write_bytes(entry.reference_path.read_bytes())
    return entry


# ----------------------------------------------------------------- versions (rendering: lbf.datagen.tasks)

def _versions() -> dict[str, Any]:
    from lbf.datagen.mitsuba_setup import init_mitsuba

    variant = init_mitsuba()
    import drjit as dr
    import mitsuba as mi

    return {"mitsuba": mi.__version__, "drjit": dr.__version__, "variant": variant, "lbf": __version__,
            "renderer": "lbf.datagen.renderer"}


def _config_from_dict(d: dict[str, Any]) -> DatagenConfig:
    from lbf.config import config_from_dict

    return config_from_dict(DatagenConfig, d)


# ----------------------------------------------------------------- the run (main side)

@dataclass
class DatagenSummary:
    """What a run did: items rendered now, items found valid and skipped, total seconds."""

    rendered: int
    skipped: int
    seconds: float
    manifest: Manifest


def _open_dataset(cfg: DatagenConfig) -> Manifest:
    """The folder's manifest (a resumed run) or a new empty one; refuses foreign or mismatched folders."""
    root = Path(cfg.out)
    if (root / MANIFEST_NAME).exists():
        try:
            manifest = load_manifest(root)
        except DatasetError as exc:
            raise DatagenError(str(exc)) from None
        saved = {**NEW_FIELD_DEFAULTS, **manifest.config}  # manifests older than these fields meant their defaults
        check_same_config(saved, config_to_dict(cfg), RESUMABLE_FIELDS, str(root))
        return manifest
    if (root / SCENES_DIR).exists() and any((root / SCENES_DIR).iterdir()):
        raise DatagenError(f"{root}: has a {SCENES_DIR}/ folder but no manifest.json; not a dataset made by "
                           "'lbf datagen', refusing to write into it")
    return Manifest(root, [], {}, {})


def remove_own_temporaries(cfg: DatagenConfig) -> list[Path]:
    """Delete the temporary files a killed run left in ``cfg.out``; returns them.

    Only names that lbf.fsutil's atomic writes make for the files of this layout
    (manifest, references, buffers, sidecars) are touched.
    """
    root = Path(cfg.out)
    removed = []
    candidates = [(root, [MANIFEST_NAME])]
    names = [REFERENCE_NAME] + [buffer_filename(s) for s in cfg.spp]
    names += [samples_path(buffer_filename(s)).name for s in cfg.spp]
    for i in range(cfg.scenes):
        candidates.append((root / SCENES_DIR / scene_plan(cfg, i)[0], names))
    for folder, targets in candidates:
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.name.startswith(".") and p.is_file() and any(
                    is_temporary_of(p.name, t) or is_temporary_of(p.name, t, ".npz") for t in targets):
                p.unlink()
                removed.append(p)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def folder_lock(root: Path) -> Iterator[None]:
    """Hold ``root/.datagen.lock`` (our pid) while writing; a lock of a dead process is taken over."""
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_NAME
    for _attempt in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _pid_alive(pid):
                raise DatagenError(f"{root}: another 'lbf datagen' (pid {pid}) is writing this folder; wait for it "
                                   f"to finish (or delete {path} if that process is not datagen)") from None
            if pid == os.getpid():
                raise DatagenError(f"{root}: this process already holds {path}") from None
            path.unlink(missing_ok=True)  # stale: its process is gone (killed run)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()}\n")
        break
    else:
        raise DatagenError(f"{root}: could not take {path}")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def generate(cfg: DatagenConfig, on_item: Callable[[dict[str, Any]], None] | None = None,
             log: Callable[[str], None] | None = None) -> DatagenSummary:
    """Render (or resume) the dataset of ``cfg``. ``on_item`` is called after each item is recorded.

    Raises UsageError for a bad config, DatagenError for a folder that cannot be used
    (different config, foreign folder, another datagen writing it), DiskFullError for a
    full disk (the manifest then lists only the files that were completely written).
    ``log`` receives one-line notes (removed temporaries).
    """
    cfg.validate()
    check_result_folder("--out", cfg.out)
    with folder_lock(Path(cfg.out)):
        t_start = time.perf_counter()
        run = _Run(cfg, _open_dataset(cfg), on_item)
        removed = remove_own_temporaries(cfg)
        if removed and log is not None:
            log(f"removed {len(removed)} temporary files left by an interrupted run")
        run.plan()
        run.write_manifest()
        run.render()
        run.write_manifest()
        return DatagenSummary(run.rendered, run.skipped, time.perf_counter() - t_start, run.manifest)


class _Run:
    """One datagen run over a dataset folder: what is kept, what to render, the manifest after each item."""

    def __init__(self, cfg: DatagenConfig, manifest: Manifest, on_item: Callable[[dict[str, Any]], None] | None):
        self.cfg, self.root, self.on_item = cfg, Path(cfg.out), on_item
        self.manifest = manifest
        self.old_entries = {e.id: e for e in manifest.scenes}
        manifest.config = config_to_dict(cfg)
        manifest.versions = _versions()
        manifest.extra = {"complete": False, "planned_scenes": cfg.scenes, "generator": "lbf datagen"}
        self.entries: dict[int, SceneEntry] = {}
        self.kept_levels: dict[int, list[int]] = {}
        self.kept_timings: dict[int, dict[str, float]] = {}
        self.todo: list[tuple[int, list[str | int]]] = []
        self.source = open_reference_source(cfg)
        #: Scene entries of --references-from whose reference was copied in this run, by scene index.
        self.copied: dict[int, SceneEntry] = {}
        self.skipped = 0
        self.rendered = 0
        self.bar: Any = None

    def plan(self) -> None:
        """Validate every expected file; keep the good ones and list the items to render."""
        cfg = self.cfg
        for i in range(cfg.scenes):
            sid, family, seed = scene_plan(cfg, i)
            folder = self.root / SCENES_DIR / sid
            old = self.old_entries.get(sid)
            items: list[str | int] = [REFERENCE_ITEM, *sorted(cfg.spp)]
            if self.source is not None and not item_is_valid(cfg, folder, REFERENCE_ITEM):
                self.copied[i] = copy_reference(cfg, self.source, i, folder)
            valid = {it for it in items if item_is_valid(cfg, folder, it)}
            pending = [it for it in items if it not in valid]
            self.skipped += len(valid)
            self.kept_levels[i] = sorted(int(s) for s in valid if s != REFERENCE_ITEM)
            self.kept_timings[i] = {k: v for k, v in (old.timings if old else {}).items()
                                    if k in {item_key(it) for it in valid}}
            if REFERENCE_ITEM in valid:
                params = dict(old.params) if old else {}
                if i in self.copied:  # the source's scene parameters describe its reference
                    params = {k: v for k, v in self.copied[i].params.items() if k != "item_seeds"}
                    seeds = self.copied[i].params.get("item_seeds", {})
                    if REFERENCE_ITEM in seeds:
                        params["item_seeds"] = {REFERENCE_ITEM: seeds[REFERENCE_ITEM]}
                if not params:
                    spec = make_scene(family, seed, cfg.width, cfg.height)
                    params = {**spec.params, "time_strata": spec.time_strata}
                info = dict(old.reference) if old and old.reference else {}
                if i in self.copied:
                    info = {**self.copied[i].reference, "copied_from": str(self.copied[i].reference_path)}
                if not info:  # a manifest from before the entry existed (or lost): measure the file
                    from lbf import exr

                    info = reference_info(cfg, exr.read_reference(folder / REFERENCE_NAME))
                self.entries[i] = self._entry(i, params, info)
            if pending:
                self.todo.append((i, pending))

    def _entry(self, i: int, params: dict[str, Any], ref_info: dict[str, Any]) -> SceneEntry:
        sid, family, seed = scene_plan(self.cfg, i)
        return SceneEntry(id=sid, family=family, seed=seed, params=params, spp=list(self.kept_levels[i]),
                          ref_spp=int(ref_info.get("spp", self.cfg.ref_spp)), timings=dict(self.kept_timings[i]),
                          root=self.root, reference=dict(ref_info))

    def write_manifest(self) -> None:
        m = self.manifest
        m.scenes = [self.entries[i] for i in sorted(self.entries)]
        m.extra["complete"] = len(m.scenes) == self.cfg.scenes and all(
            sorted(e.spp) == sorted(self.cfg.spp) for e in m.scenes)
        save_manifest(m)

    def record(self, msg: dict[str, Any]) -> None:
        """One item's file is written: enter it in the manifest (rewritten at once)."""
        i, item = msg["index"], msg["item"]
        if item == REFERENCE_ITEM:
            self.entries[i] = self._entry(i, {**msg["params"], "time_strata": msg["time_strata"]}, msg["reference"])
        entry = self.entries[i]
        entry.timings[item_key(item)] = float(msg["seconds"])
        entry.params.setdefault("item_seeds", {})[item_key(item)] = int(msg["seed"])
        if item != REFERENCE_ITEM and int(item) not in entry.spp:
            entry.spp = sorted([*entry.spp, int(item)])
        self.write_manifest()
        self.rendered += 1
        if self.bar is not None:
            self.bar.update(1)
        if self.on_item is not None:
            self.on_item(msg)

    def render(self) -> None:
        from tqdm import tqdm

        n_todo = sum(len(items) for _, items in self.todo)
        self.bar = tqdm(total=n_todo + self.skipped, initial=self.skipped, unit="item",
                        desc=f"datagen {self.root.name}", disable=not self.cfg.progress, dynamic_ncols=True)
        try:
            from lbf.datagen.tasks import run_items

            run_items(self.cfg, self.todo, self.record)  # in-process, local pool or Ray (lbf.executor)
        finally:
            self.bar.close()


# ----------------------------------------------------------------- entry point

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lbf datagen",
        description="Render a randomised procedural dataset: for each scene, noisy feature buffers at every --spp "
                    "level and a --ref-spp reference, in the lbf dataset layout (manifest.json + scenes/<id>/). "
                    "Rerun the same command to resume: finished files are validated and skipped, corrupt ones "
                    "re-rendered; a different config for the same --out is refused. "
                    f"Families: {', '.join(FAMILIES)} (see docs/datagen.md).")
    add_config_arguments(p, DatagenConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(DatagenConfig, args)
    if "samples_spp" not in vars(args):  # the default applies only where it fits (adaptive levels have none)
        keep = () if cfg.adaptive is not None else tuple(s for s in cfg.samples_spp if s in cfg.spp)
        cfg = dataclasses.replace(cfg, samples_spp=keep or (0,))
    # errors (UsageError, DatagenError, ConfigMismatch, DiskFullError) become one line in lbf.errors.run_cli
    summary = generate(cfg, log=lambda msg: print(f"lbf datagen: {msg}", file=sys.stderr))
    n = len(summary.manifest.scenes)
    print(f"lbf datagen: {cfg.out}: {summary.rendered} items rendered, {summary.skipped} already present, "
          f"{n}/{cfg.scenes} scenes, {summary.seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
