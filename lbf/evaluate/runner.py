"""Run every method on every scene and spp level of a dataset; keep results.csv and the outputs.

Every method gets the same inputs (the dataset's buffer file of that scene and
spp) and every metric the same border crop. Outputs are cached as RGB EXR under
``REPORT/outputs/<scene>/spp0004/<method>.exr`` with their wall time in the
header, so an interrupted run resumes: rows already in results.csv are kept,
outputs already on disk are scored without running the method again.

Every row and cached output carries the identity of what it was computed from:
``dataset`` (a digest of the manifest's config and versions) and ``input_sha256``
(a digest of the noisy buffer file, its sidecar and the reference). A row or an
output is reused only when both match the current inputs, so a report folder
never mixes numbers of another dataset, even without its config.json.

With ``--ray-address`` the method rows run as Ray tasks (lbf.evaluate.cluster):
the driver sends the inputs, writes the outputs and scores them exactly as here;
equal-time rows stay on the driver.

Only a method's own failure (import, construction, an exception or a bad
output) is recorded as a ``failed`` row; errors of the run itself (a full disk,
an unusable folder) propagate as LbfError / OSError.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lbf.buffers import BufferError, PixelBuffers, Reference
from lbf.config import check_same_config, config_to_dict, save_config
from lbf.dataset import Manifest, SceneEntry, load_manifest
from lbf.errors import LbfError, one_line
from lbf.evaluate.config import EQUAL_TIME, RESULT_DEFINING_FIELDS, EvaluateConfig
from lbf.evaluate.results import FAILED, OK, RESULTS_NAME, SKIPPED, ResultRow, read_results, write_results
from lbf.exr import read_buffers, read_header, read_image_size, read_reference, read_rgb, samples_path, write_rgb
from lbf.fsutil import check_result_folder, hash_file
from lbf.methods import MODEL_METHODS, Denoiser, create_method
from lbf.metrics import crop_border, psnr, relmse, ssim

CONFIG_NAME = "config.json"
OUTPUTS_DIR = "outputs"
WARMUP_SIZE = 48


class EvaluateError(LbfError, ValueError):
    """The evaluation cannot start (bad dataset, unknown scene, incompatible report folder)."""


def output_path(out_dir: str | Path, scene_id: str, spp: int, method: str) -> Path:
    """Cached output image of ``method`` on ``scene_id`` at ``spp``."""
    return Path(out_dir) / OUTPUTS_DIR / scene_id / f"spp{int(spp):04d}" / f"{method}.exr"


def score(image: np.ndarray, reference: np.ndarray, border: int) -> tuple[float, float, float]:
    """(relMSE eps 0.01, PSNR dB, SSIM) of (H, W, 3) ``image`` against ``reference`` after the border crop."""
    a, b = crop_border(image, border), crop_border(reference, border)
    if a.size == 0:
        raise EvaluateError(f"--border {border} leaves no pixels of a {image.shape[1]}x{image.shape[0]} image")
    return relmse(a, b), psnr(a, b), ssim(a, b)


def dataset_digest(manifest: Manifest) -> str:
    """16 hex digits identifying a dataset: sha256 of its manifest's config and versions."""
    text = json.dumps({"config": manifest.config, "versions": manifest.versions}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _file_sha256(h: "hashlib._Hash", path: Path) -> None:
    if not path.exists():
        h.update(b"<missing>")
        return
    hash_file(h, path)


def input_digest(scene: SceneEntry, spp: int) -> str:
    """16 hex digits of sha256 over the bytes of the row's inputs: buffer file, its sidecar, the reference."""
    h = hashlib.sha256()
    for path in (scene.buffer_path(spp), samples_path(scene.buffer_path(spp)), scene.reference_path):
        h.update(path.name.encode())
        _file_sha256(h, path)
    return h.hexdigest()[:16]


def render_time(scene: SceneEntry, spp: int) -> float:
    """Render time in seconds of ``scene``'s ``spp`` buffer, from the manifest (NaN when not recorded)."""
    v = scene.timings.get(f"spp{int(spp)}")
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def render_cost_per_spp(scene: SceneEntry) -> tuple[float, int]:
    """(seconds per sample per image, level it came from): the smallest T(s)/s over the scene's levels.

    Manifest timings include a fixed per-render cost (kernel compilation, set-up),
    so T(s)/s = a/s + b overestimates the marginal cost b of a sample; the
    smallest ratio over the levels is the tightest such bound. ValueError when
    no level has a positive timing.
    """
    ratios = [(render_time(scene, s) / s, s) for s in scene.spp if render_time(scene, s) > 0]
    if not ratios:
        raise ValueError(f"manifest has no render timings 'spp<N>' for scene {scene.id}")
    return min(ratios)


def equal_time_level(scene: SceneEntry, spp: int, peer_time: float) -> tuple[int, float, str]:
    """The spp level the noisy input would reach if ``peer_time`` seconds went to rendering instead.

    budget = spp + peer_time / cost, cost from render_cost_per_spp. Returns
    (largest level of the dataset <= budget, budget in spp, explanation).
    """
    per_spp, from_level = render_cost_per_spp(scene)
    budget = spp + peer_time / per_spp
    levels = sorted(s for s in scene.spp if s <= budget + 1e-9)
    level = levels[-1] if levels else spp
    note = (f"budget {budget:.2f} spp = {spp} spp + {peer_time:.3g} s / {per_spp * 1e3:.3g} ms per spp "
            f"(manifest render time of the {from_level}-spp buffer / {from_level}); used dataset level "
            f"{level} spp (closest <= budget, not re-rendered)")
    if level < budget and level == max(scene.spp):
        note += "; budget exceeds the highest level in the dataset"
    return level, budget, note


def _error_text(exc: BaseException) -> str:
    """A failed row's ``error`` cell: the exception type and its first line."""
    return f"{type(exc).__name__}: {one_line(exc)}"


def _check_output(image: Any, h: int, w: int) -> np.ndarray:
    arr = np.asarray(image)
    if arr.shape != (h, w, 3):
        raise ValueError(f"output has shape {arr.shape}, expected {(h, w, 3)}")
    arr = arr.astype(np.float32, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError(f"output holds {int((~np.isfinite(arr)).sum())} NaN/Inf values")
    return arr


@dataclass
class Evaluation:
    """What a run produced: rows in table order plus warnings for the caller to show."""

    config: EvaluateConfig
    manifest: Manifest
    scenes: list[SceneEntry]
    rows: list[ResultRow]
    warnings: list[str] = field(default_factory=list)
    ran: int = 0          # rows computed in this run
    kept: int = 0         # rows kept from a previous run

    @property
    def out_dir(self) -> Path:
        return Path(self.config.out)

    @property
    def method_order(self) -> list[str]:
        names = list(self.config.methods) + list(self.config.named_models())
        if self.config.equal_time:
            names.append(EQUAL_TIME)
        return names


def _check_report_folder(out: Path, cfg: EvaluateConfig) -> None:
    """Refuse a report folder whose config.json names other result-defining settings (data, border, model)."""
    check_result_folder("--out", out)
    path = out / CONFIG_NAME
    if not path.exists():
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise EvaluateError(f"{path}: unreadable ({exc})") from None
    new = config_to_dict(cfg)

    def canonical(d: dict[str, Any]) -> dict[str, Any]:  # the same folder spelled differently is the same
        keys = [k for k in RESULT_DEFINING_FIELDS if k in old]
        return {k: (str(Path(d[k]).resolve()) if k in ("data", "model") and d.get(k) else d.get(k)) for k in keys}

    check_same_config(canonical(old), canonical(new), (), str(out))
    # a --models name keeps its model file; new names may be added to a folder
    old_models = {n: p for n, _, p in (e.partition("=") for e in old.get("models") or ())}
    for name, path in cfg.named_models().items():
        if name in old_models and Path(old_models[name]).resolve() != Path(path).resolve():
            raise EvaluateError(f"{out}: --models {name} was {old_models[name]} there, now {path}; "
                                "use another name or a fresh --out")


def _check_border(cfg: EvaluateConfig, scenes: list[SceneEntry]) -> None:
    """Refuse a --border that leaves no pixels of some scene's reference (read from its header)."""
    for scene in scenes:
        try:
            h, w = read_image_size(scene.reference_path)
        except BufferError:
            continue  # an unreadable reference is that scene's rows' failure
        if 2 * cfg.border >= min(h, w):
            raise EvaluateError(f"--border {cfg.border} leaves no pixels of scene {scene.id} ({w}x{h}); "
                                f"use --border < {(min(h, w) + 1) // 2}")


def _select_scenes(manifest: Manifest, cfg: EvaluateConfig) -> list[SceneEntry]:
    if not manifest.scenes:
        raise EvaluateError(f"{manifest.root}: the manifest lists no scenes")
    if cfg.scenes is None:
        return list(manifest.scenes)
    known = {s.id for s in manifest.scenes}
    unknown = [s for s in cfg.scenes if s not in known]
    if unknown:
        raise EvaluateError(f"{manifest.root}: no scene {', '.join(unknown)} in the manifest")
    return [manifest.scene(s) for s in cfg.scenes]


class _SceneInputs:
    """Lazily read and cache one scene's reference and its buffers per (spp, with samples)."""

    def __init__(self, scene: SceneEntry) -> None:
        self.scene = scene
        self._ref: Reference | BufferError | None = None
        self._bufs: dict[tuple[int, bool], PixelBuffers | BufferError] = {}

    def reference(self) -> Reference:
        if self._ref is None:
            try:
                self._ref = read_reference(self.scene.reference_path)
            except BufferError as exc:
                self._ref = exc
        if isinstance(self._ref, BufferError):
            raise self._ref
        return self._ref

    def buffers(self, spp: int, samples: bool) -> PixelBuffers:
        key = (spp, samples)
        if key not in self._bufs:
            try:
                self._bufs[key] = read_buffers(self.scene.buffer_path(spp), load_samples=samples)
            except BufferError as exc:
                self._bufs[key] = exc
        got = self._bufs[key]
        if isinstance(got, BufferError):
            raise got
        return got


def run_evaluation(cfg: EvaluateConfig, log: Callable[[str], None] | None = None) -> Evaluation:
    """Evaluate ``cfg.methods`` on the dataset ``cfg.data``; write results.csv and outputs under ``cfg.out``.

    Methods that fail to import, fail to construct or raise are recorded as
    ``failed`` rows with the error text; the run goes on. ``log`` receives
    one-line warnings and notes (None: keep them in the returned Evaluation).
    Raises EvaluateError (bad dataset, folder or --border), DiskFullError.
    """
    run = _EvalRun(cfg, log)
    run.plan()
    run.build_methods()
    if cfg.warmup and run.pending:
        _warm_up(run.methods, run.pending, run.say)
    run.compute()
    return run.finish()


def _open_dataset(cfg: EvaluateConfig) -> tuple[Manifest, list[SceneEntry]]:
    if not cfg.data:
        raise EvaluateError("no dataset given (--data)")
    if not cfg.out:
        raise EvaluateError("no report folder given (--out)")
    manifest = load_manifest(cfg.data)  # DatasetError (an LbfError) names the problem
    return manifest, _select_scenes(manifest, cfg)


class _EvalRun:
    """The steps of one evaluation: open and check, plan the rows, build methods, compute, save."""

    def __init__(self, cfg: EvaluateConfig, log: Callable[[str], None] | None) -> None:
        manifest, scenes = _open_dataset(cfg)
        out = Path(cfg.out)
        _check_report_folder(out, cfg)
        _check_border(cfg, scenes)
        self.cfg, self.out, self.scenes = cfg, out, scenes
        self.ev = Evaluation(cfg, manifest, scenes, [])
        self.say = log or self.ev.warnings.append
        self.dataset = dataset_digest(manifest)
        self.results_path = out / RESULTS_NAME
        self.digests: dict[tuple[str, int], str] = {}
        self.model_digests: dict[str, str] = {}
        self.tasks: list[tuple[SceneEntry, int, str]] = []
        self.pending: list[tuple[SceneEntry, int, str]] = []
        self.remote: list[tuple[SceneEntry, int, str]] = []  # rows for Ray tasks (--ray-address)
        self.rows: dict[tuple[str, int, str], ResultRow] = {}
        self.methods: dict[str, Denoiser | str] = {}
        out.mkdir(parents=True, exist_ok=True)
        save_config(out / CONFIG_NAME, cfg)

    def _existing_rows(self) -> dict[tuple[str, int, str], ResultRow]:
        """Rows of results.csv computed from this dataset (rows of any other dataset are dropped)."""
        if not self.results_path.exists():
            return {}
        try:
            rows = read_results(self.results_path)
        except (ValueError, KeyError) as exc:
            raise EvaluateError(f"{self.results_path}: {exc}; use a fresh --out folder") from None
        foreign = [r for r in rows if r.dataset != self.dataset]
        if foreign:
            self.say(f"{self.results_path}: {len(foreign)} rows come from another dataset (or an older lbf); "
                     "they are dropped and recomputed")
        return {r.key: r for r in rows if r.dataset == self.dataset}

    def digest(self, scene: SceneEntry, spp: int, name: str = "") -> str:
        """input_digest of (scene, spp), computed once per run; for a row that runs a model file (lbf, --models)
        it also covers that file's bytes, so a changed model (e.g. a newly shipped default) is recomputed."""
        key = (scene.id, spp)
        if key not in self.digests:
            self.digests[key] = input_digest(scene, spp)
        model = self._model_digest(name)
        if not model:
            return self.digests[key]
        return hashlib.sha256((self.digests[key] + model).encode()).hexdigest()[:16]

    def _model_digest(self, name: str) -> str:
        """sha256 of the model file row ``name`` runs ('' for rows without one or a missing file); for lbf-select
        also of the selector beside it (NAME.selector.json), which it blends with when there is one."""
        if name in self.model_digests:
            return self.model_digests[name]
        path: str | Path | None = self.cfg.model_file(name)
        if name in MODEL_METHODS and path is None:
            from lbf.inference.method import DEFAULT_MODEL

            path = DEFAULT_MODEL
        h = hashlib.sha256()
        if path is not None and Path(path).is_file():
            _file_sha256(h, Path(path))
            if name == "lbf-select":
                from lbf.filter.selector import selector_path_for

                selector = selector_path_for(path)
                if selector.is_file():
                    _file_sha256(h, selector)
            self.model_digests[name] = h.hexdigest()
        else:
            self.model_digests[name] = ""
        return self.model_digests[name]

    def plan(self) -> None:
        """The (scene, spp, method) rows wanted, and which of them must be computed."""
        cfg = self.cfg
        if cfg.model and not set(MODEL_METHODS) & set(cfg.methods):
            self.say("--model is given but neither 'lbf' nor 'lbf-select' is among --methods: the model is not used")
        for scene in self.scenes:
            missing = [s for s in cfg.spp if s not in scene.spp]
            if missing:
                self.say(f"scene {scene.id}: no buffers at spp {' '.join(map(str, missing))} in the manifest; skipped")
            self.tasks.extend((scene, spp, m) for spp in cfg.spp if spp in scene.spp for m in self.ev.method_order)
        self.rows = self._existing_rows()
        self.pending = [t for t in self.tasks if not self._keep(t)]
        self.ev.kept = len(self.tasks) - len(self.pending)
        if cfg.ray_address:  # method rows run as Ray tasks (lbf.evaluate.cluster); equal-time rows stay here
            self.remote = [t for t in self.pending if t[2] != EQUAL_TIME]
            self.pending = [t for t in self.pending if t[2] == EQUAL_TIME]

    def _keep(self, task: tuple[SceneEntry, int, str]) -> bool:
        scene, spp, name = task
        row = self.rows.get((scene.id, spp, name))
        if row is None or (row.status != OK and self.cfg.retry_failed):
            return False
        return row.input_sha256 == self.digest(scene, spp, name)

    def build_methods(self) -> None:
        """Build the methods that have work; a failure is that method's rows, not the run's."""
        for name in dict.fromkeys(t[2] for t in self.pending):
            if name == EQUAL_TIME:
                continue
            model = self.cfg.model_file(name)
            try:
                if name in self.cfg.named_models():  # a --models row: the lbf method with its own model file
                    self.methods[name] = create_method("lbf", model=model)
                else:
                    self.methods[name] = create_method(name, **({"model": model} if model else {}))
            except Exception as exc:  # noqa: BLE001 - ImportError, TypeError, missing model file...: row data
                self.methods[name] = f"could not create method: {_error_text(exc)}"
                self.say(f"method {name}: {self.methods[name]}")

    def save(self) -> None:
        rank = {m: i for i, m in enumerate(self.ev.method_order)}
        scene_rank = {s.id: i for i, s in enumerate(self.scenes)}
        ordered = sorted(self.rows.values(), key=lambda r: (scene_rank.get(r.scene, len(scene_rank)), r.scene,
                                                            r.spp, rank.get(r.method, len(rank)), r.method))
        write_results(self.results_path, ordered)

    def compute(self) -> None:
        bar = _progress(len(self.pending) + len(self.remote), self.cfg.progress)
        si: _SceneInputs | None = None
        try:
            if self.remote:  # first: the equal-time rows below take their budget from these
                from lbf.evaluate.cluster import run_rows

                for row in run_rows(self.cfg, self.remote, self.say, self.digest):
                    row.dataset = self.dataset  # run_rows set input_sha256
                    self.rows[row.key] = row
                    self.ev.ran += 1
                    self.save()
                    bar.update(1)
            for scene, spp, name in self.pending:
                bar.set_postfix_str(f"{scene.id} {spp}spp {name}", refresh=False)
                if si is None or si.scene.id != scene.id:
                    si = _SceneInputs(scene)  # tasks come scene by scene: hold one scene's buffers at a time
                digest = self.digest(scene, spp, name)
                if name == EQUAL_TIME:
                    row = _equal_time_row(si, spp, self.rows.get((scene.id, spp, self.cfg.equal_time_peer)),
                                          self.cfg, self.out, digest)
                else:
                    row = _method_row(si, spp, name, self.methods[name], self.cfg, self.out, digest)
                row.dataset, row.input_sha256 = self.dataset, digest
                self.rows[row.key] = row
                self.ev.ran += 1
                self.save()
                bar.update(1)
        finally:
            bar.close()
        if not self.pending and not self.remote:
            self.save()  # rewrites the same rows: keeps the file in table order, drops foreign ones

    def finish(self) -> Evaluation:
        wanted = {(t[0].id, t[1], t[2]) for t in self.tasks}
        self.ev.rows = [r for r in read_results(self.results_path) if r.key in wanted]
        return self.ev


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="lbf evaluate", unit="row", disable=not enabled, dynamic_ncols=True)


def _warm_up(methods: dict[str, Denoiser | str], pending: list[tuple[SceneEntry, int, str]],
             say: Callable[[str], None], attempts: int = 3) -> None:
    """Run each method once on a small crop so JIT compilation and model loading stay out of the times.

    A crop that fails (e.g. no per-sample records at that spp) is retried on the
    method's next pending input, up to ``attempts`` inputs.
    """
    for name, method in methods.items():
        if isinstance(method, str):
            continue
        inputs = list(dict.fromkeys((s.id, p) for s, p, m in pending if m == name))[:attempts]
        scenes = {s.id: s for s, _, _ in pending}
        errors = []
        for scene_id, spp in inputs:
            try:
                bufs = read_buffers(scenes[scene_id].buffer_path(spp), load_samples=method.needs_samples)
                n = WARMUP_SIZE
                method.denoise(bufs.crop(0, min(n, bufs.height), 0, min(n, bufs.width)))
                break
            except Exception as exc:  # noqa: BLE001 - the timed run will record the error
                errors.append(f"{scene_id} @ {spp} spp: {_error_text(exc)}")
        else:
            if errors:
                say(f"method {name}: warm-up failed, its first timed row may include compilation "
                    f"({'; '.join(errors)})")


def _run_method(method: Denoiser, bufs: PixelBuffers) -> tuple[np.ndarray, float]:
    """(checked output image, wall seconds of the denoise call)."""
    t0 = time.perf_counter()
    result = method.denoise(bufs)
    wall = time.perf_counter() - t0
    return _check_output(result, bufs.height, bufs.width), wall


def _cached_output(path: Path, digest: str) -> tuple[np.ndarray, float] | None:
    """(image, wall time) of an output cached for these very inputs, or None."""
    if not path.exists():
        return None
    try:
        header = read_header(path)
        if "wall_time_s" not in header or header.get("inputs_sha256") != digest:
            return None
        return read_rgb(path), float(header["wall_time_s"])
    except (BufferError, ValueError):
        return None


def _method_row(si: _SceneInputs, spp: int, name: str, method: Denoiser | str, cfg: EvaluateConfig,
                out: Path, digest: str) -> ResultRow:
    """One method's row. The method's failure is the row's result; writing the output is not guarded."""
    scene = si.scene
    row = ResultRow(scene.id, scene.family, spp, name, FAILED, render_time_s=render_time(scene, spp),
                    input_spp=spp)
    if isinstance(method, str):
        row.error = method
        return row
    path = output_path(out, scene.id, spp, name)
    cached = _cached_output(path, digest)  # scored before the CSV row was written (interrupted run)
    if cached is None and method.needs_samples and not samples_path(scene.buffer_path(spp)).exists():
        # the dataset lacks the input at this level: not the method's failure
        row.status = SKIPPED
        row.note = f"no per-sample records at {spp} spp in the dataset ({name} needs them)"
        return row
    try:
        ref = si.reference()
        if cached is not None:
            image, wall = cached
            row.note = "output reused from the cache"
        else:
            bufs = si.buffers(spp, bool(method.needs_samples))
            if bufs.color.shape != ref.mean.shape:
                raise BufferError(f"{scene.buffer_path(spp)}: image {bufs.color.shape} differs from the "
                                  f"reference {ref.mean.shape}")
            image, wall = _run_method(method, bufs)
    except Exception as exc:  # noqa: BLE001 - any failure of one method on one input is that row's result
        row.error = _error_text(exc)
        return row
    if cached is None:
        write_rgb(path, image, {"wall_time_s": wall, "method": name, "scene_id": scene.id, "spp": spp,
                                "inputs_sha256": digest})
    row.relmse, row.psnr, row.ssim = score(image, ref.mean, cfg.border)
    row.time_s = wall
    row.status = OK
    return row


def _equal_time_row(si: _SceneInputs, spp: int, peer: ResultRow | None, cfg: EvaluateConfig,
                    out: Path, digest: str) -> ResultRow:
    scene = si.scene
    row = ResultRow(scene.id, scene.family, spp, EQUAL_TIME, SKIPPED, time_s=0.0, input_spp=spp)
    if peer is None or not peer.ok or not (peer.time_s >= 0):
        row.note = f"no successful {cfg.equal_time_peer!r} row to take the time budget from"
        return row
    try:
        level, _budget, row.note = equal_time_level(scene, spp, peer.time_s)
    except ValueError as exc:  # no render timings in the manifest: nothing to compare at equal time
        row.note = str(exc)
        return row
    row.input_spp = level
    row.render_time_s = render_time(scene, level)
    row.note = f"peer {cfg.equal_time_peer} {peer.time_s:.3g} s; " + row.note
    try:
        ref = si.reference()
        image = si.buffers(level, False).color
    except BufferError as exc:
        row.status = FAILED
        row.error = _error_text(exc)
        return row
    write_rgb(output_path(out, scene.id, spp, EQUAL_TIME), image,
              {"wall_time_s": 0.0, "method": EQUAL_TIME, "scene_id": scene.id, "spp": level, "inputs_sha256": digest})
    row.relmse, row.psnr, row.ssim = score(image, ref.mean, cfg.border)
    row.status = OK
    return row
