"""The oracle-θ ceiling: per-pixel filter parameters fitted directly to the reference, no network.

For one noisy image, θ is optimised per pixel with Adam through the differentiable filter
(lbf.filter.torch_filter) to minimise the relative MSE against the reference. θ is parameterised as
the network outputs it, θ = softplus(min(z, SOFTPLUS_CAP)) (lbf.model), and Adam moves z, so the
oracle can reach exactly the θ range a network can. Each output pixel depends on its own θ only, so
the problem separates per pixel: every pixel keeps the best θ it has seen (the starting θ included),
and its loss never ends above the starting one. No network can beat this with the same filter and
inputs; it is the filter's ceiling.

The reference itself is noisy (2048 spp on glass and indirect scenes), and a per-pixel fit follows
that noise too. ``second_reference`` names a folder with an independent reference per scene
(``<scene_id>/reference.exr``, bench/render_second_reference.py); every method is then also scored
against it, which the fit never saw.

The input's own noise is followed too: a θ chosen per pixel knowing the reference can pick the neighbours
whose noise happens to cancel. ``second_input`` names a dataset with another, independent noise realisation
of the same scenes (``lbf datagen --references-from DATA --noise-seed 1``); the θ fitted on DATA's input is
applied unchanged to that input, and every method is scored on it (column ``relmse_x``). That score has
no noise fitting in it, but it is pessimistic: the θ map was tuned to DATA's noise and meets other noise.
``fit_inputs`` fits θ to the mean loss over several realisations (the mean over K inputs tends, as K grows,
to the best θ map that does not depend on the noise); scored on a realisation it never saw, that is an
achievable error for a θ map that knows the scene but not the noise.

``stride`` > 1 fits and scores the pixels of a regular sub-grid inside the border (every stride-th
row and column): each pixel is fitted alone, so the sub-grid mean is an unbiased estimate of the
whole image's, at 1/stride² the cost. Every method is scored on the same pixels.

    python -m lbf.train.oracle --data data/test --out out/oracle --spp 4 8 --stride 2
"""
from __future__ import annotations

import argparse
import csv
import io
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from lbf import channels as ch
from lbf.config import (add_config_arguments, check_same_config, config_from_args, config_to_dict, load_config,
                        save_config)
from lbf.errors import UsageError, run_cli
from lbf.filter.config import COLOR_DISTANCES, TYPICAL_THETA, FilterConfig
from lbf.filter_inputs import FilterInputs
from lbf.model import SOFTPLUS_CAP

#: Methods of a table row, in column order ("oracle-<variant>" for each fitted variant).
BASE_METHODS = ("noisy", "cbf", "lbf", "oidn")
#: Starting θ below this is raised to it (softplus never reaches 0; the fixed θ has world = 0).
THETA_FLOOR = 1e-4
RESULT_FIELDS = ("scene", "family", "spp", "method", "relmse_a", "relmse_b", "relmse_a_full", "relmse_x",
                 "loss_start", "loss_end", "iterations", "seconds")
#: Fields that may change between runs into the same --out (they choose what is computed, not how).
RERUN_FIELDS = ("spp", "scenes", "variants", "threads", "progress")


def _h(text: str, **extra: Any) -> dict:
    return {"help": text, **extra}


@dataclass(frozen=True)
class OracleConfig:
    """``python -m lbf.train.oracle``: every field is a flag, saved as OUT/config.json."""

    data: str = field(default="data/test", metadata=_h("dataset folder made by 'lbf datagen' (read only)"))
    out: str = field(default="out/oracle", metadata=_h("result folder: config.json, results.csv (reruns resume)"))
    spp: tuple[int, ...] = field(default=(4, 8, 16, 32), metadata=_h("spp levels"))
    scenes: tuple[str, ...] = field(default=(), metadata=_h("scene ids (empty: every scene)"))
    variants: tuple[str, ...] = field(default=("bilateral", "nlm"), metadata=_h("filter variants to fit"))
    iterations: int = field(default=60, metadata=_h("Adam steps per pixel"))
    lr: float = field(default=0.2, metadata=_h("Adam learning rate on the pre-softplus z"))
    loss_epsilon: float = field(default=0.01, metadata=_h("epsilon of the relative-MSE loss and metric"))
    radius: int = field(default=27, metadata=_h("filter window radius"))
    border: int = field(default=8, metadata=_h("pixels cropped on every side before scoring (as lbf evaluate)"))
    stride: int = field(default=1, metadata=_h("fit and score every stride-th row and column inside the border"))
    chunk_pixels: int = field(default=4096, metadata=_h("pixels optimised together (bounds memory)"))
    nlm_start: float = field(default=TYPICAL_THETA[ch.THETA_NLM_COLOR],
                             metadata=_h("starting NL-means colour θ of the 'nlm' variant"))
    second_reference: str = field(default="", metadata=_h(
        "folder with an independent <scene_id>/reference.exr per scene; every method is also scored on it"))
    fit_inputs: tuple[str, ...] = field(default=(), metadata=_h(
        "datasets with more noise realisations of the same scenes (lbf datagen --noise-seed K): θ is fitted to "
        "the mean loss over DATA's input and theirs (scored as before; use --second-input for an unseen one)"))
    second_input: str = field(default="", metadata=_h(
        "dataset with another noise realisation of the same scenes (lbf datagen --references-from DATA "
        "--noise-seed 1): the fitted θ is applied to its input and every method scored on it (relmse_x)"))
    model: str = field(default="", metadata=_h("ONNX model of the 'lbf' row (empty: the shipped default)"))
    color_distance: str = field(default="linear", metadata=_h(
        "colour distance of the bilateral oracle (lbf.filter.config; the nlm variant always uses linear)",
        choices=COLOR_DISTANCES))
    threads: int = field(default=0, metadata=_h("torch threads (0: torch's default)"))
    progress: bool = field(default=True, metadata=_h("print one line per (scene, spp)"))

    def validate(self) -> None:
        checks = [
            (self.iterations >= 0, f"--iterations {self.iterations}: must be >= 0"),
            (self.lr > 0, f"--lr {self.lr}: must be > 0"),
            (self.loss_epsilon > 0, f"--loss-epsilon {self.loss_epsilon}: must be > 0"),
            (self.radius >= 1, f"--radius {self.radius}: must be >= 1"),
            (self.border >= 0, f"--border {self.border}: must be >= 0"),
            (self.stride >= 1, f"--stride {self.stride}: must be >= 1"),
            (self.chunk_pixels >= 1, f"--chunk-pixels {self.chunk_pixels}: must be >= 1"),
            (self.nlm_start > 0, f"--nlm-start {self.nlm_start}: must be > 0"),
            (all(v in ("bilateral", "nlm") for v in self.variants), f"--variants {list(self.variants)}: "
             "each must be 'bilateral' or 'nlm'"),
            (len(self.spp) >= 1 and all(s >= 1 for s in self.spp), f"--spp {list(self.spp)}: need levels >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)


@dataclass(frozen=True)
class FitSettings:
    """The optimiser of fit_theta."""

    iterations: int = 60
    lr: float = 0.2
    loss_epsilon: float = 0.01
    chunk_pixels: int = 4096


@dataclass
class OracleFit:
    """Result of fit_theta: the best θ (N, K) float32 per pixel, its filtered colour (N, 3) float32,
    its loss (N,) float64, the starting θ's loss (N,) and the mean loss of the current iterate at every
    step (iterations + 1,) (Adam's path; the kept θ is the per-pixel best of that path)."""

    theta: np.ndarray
    output: np.ndarray
    loss: np.ndarray
    loss_start: np.ndarray
    history: np.ndarray


def _inverse_softplus(theta: torch.Tensor) -> torch.Tensor:
    return theta + torch.log(-torch.expm1(-theta))


def fixed_theta(variant: str, nlm_start: float = TYPICAL_THETA[ch.THETA_NLM_COLOR]) -> np.ndarray:
    """(K,) float32 starting θ: the fixed-θ ablation's (lbf.inference.method.CBFParams), + nlm_start for 'nlm'."""
    from lbf.inference.method import CBFParams

    th = CBFParams().theta
    return np.append(th, np.float32(nlm_start)).astype(np.float32) if variant == "nlm" else th


def fit_theta(inputs: FilterInputs | Sequence[FilterInputs], reference: np.ndarray, ys: np.ndarray, xs: np.ndarray,
              fcfg: FilterConfig, start: np.ndarray, settings: FitSettings = FitSettings(),
              on_step: Callable[[int, float], None] | None = None) -> OracleFit:
    """Fit θ per pixel at pixels (ys, xs) (int arrays (N,)) of ``inputs`` to ``reference`` (H, W, 3) float32.

    ``inputs``: one FilterInputs, or several noise realisations of the same image: the loss is then the mean
    over them for one θ per pixel (a θ that cannot follow one realisation's noise); the output is the
    first one's. ``start``: (K,) or (N, K) starting θ > 0 (raised to THETA_FLOOR), K = fcfg.num_theta.
    Pixels are optimised in chunks of settings.chunk_pixels (independent problems); ``on_step(step, mean
    loss of the chunk)`` is called after every evaluation.
    """
    from lbf.filter.torch_filter import filter_pixels, image_tensors, nlm_color_distance

    ys = np.asarray(ys, np.int64).reshape(-1)
    xs = np.asarray(xs, np.int64).reshape(-1)
    n, k = ys.shape[0], fcfg.num_theta
    start = np.broadcast_to(np.asarray(start, np.float32), (n, k))
    realisations = [inputs] if isinstance(inputs, FilterInputs) else list(inputs)
    if not realisations:
        raise ValueError("fit_theta needs at least one input")
    inputs = realisations[0]
    imgs = [image_tensors(r, torch.float32, fcfg) for r in realisations]
    ref_all = torch.from_numpy(np.ascontiguousarray(reference, np.float32).reshape(-1, 3))
    theta_out = np.empty((n, k), np.float32)
    out = np.empty((n, 3), np.float32)
    best_out = np.empty(n, np.float64)
    loss_start = np.empty(n, np.float64)
    hist = np.zeros(settings.iterations + 1, np.float64)
    eps = settings.loss_epsilon
    for c0 in range(0, n, settings.chunk_pixels):
        c1 = min(n, c0 + settings.chunk_pixels)
        ty, tx = torch.from_numpy(ys[c0:c1]), torch.from_numpy(xs[c0:c1])
        ref = ref_all[ty * inputs.width + tx]
        dists = [nlm_color_distance(img, ty, tx, fcfg) if fcfg.variant == "nlm" else None for img in imgs]
        s = torch.from_numpy(np.maximum(start[c0:c1], THETA_FLOOR).astype(np.float32))
        z = _inverse_softplus(s.double()).float().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=settings.lr)
        best = torch.full((c1 - c0,), math.inf, dtype=torch.float64)
        best_theta = s.clone()
        best_pred = torch.zeros(c1 - c0, 3)
        for step in range(settings.iterations + 1):
            theta = torch.nn.functional.softplus(z.clamp(max=SOFTPLUS_CAP))
            per = torch.zeros(c1 - c0)
            for j, (img, dist) in enumerate(zip(imgs, dists)):
                p = filter_pixels(img, ty, tx, theta, fcfg, color_dist=dist)
                per = per + ((p - ref) ** 2 / (ref * ref + eps)).mean(1) / len(imgs)
                if j == 0:
                    pred = p
            with torch.no_grad():
                per64 = per.detach().double()
                better = per64 < best
                best = torch.where(better, per64, best)
                best_theta[better] = theta.detach()[better]
                best_pred[better] = pred.detach()[better]
                if step == 0:
                    loss_start[c0:c1] = per64.numpy()
                hist[step] += float(per64.sum())
            if on_step is not None:
                on_step(step, float(per64.mean()))
            if step == settings.iterations:
                break
            opt.zero_grad(set_to_none=True)
            per.sum().backward()
            opt.step()
        theta_out[c0:c1] = best_theta.numpy()
        out[c0:c1] = best_pred.numpy()
        best_out[c0:c1] = best.numpy()
    return OracleFit(theta_out, out, best_out, loss_start, hist / max(n, 1))


def apply_theta(inputs: FilterInputs, ys: np.ndarray, xs: np.ndarray, theta: np.ndarray, fcfg: FilterConfig,
                chunk_pixels: int = 4096) -> np.ndarray:
    """(N, 3) float32: the filter with θ (N, K) at pixels (ys, xs) of ``inputs`` (no fitting)."""
    from lbf.filter.torch_filter import filter_pixels, image_tensors, nlm_color_distance

    ys = np.asarray(ys, np.int64).reshape(-1)
    xs = np.asarray(xs, np.int64).reshape(-1)
    img = image_tensors(inputs, torch.float32, fcfg)
    out = np.empty((ys.shape[0], 3), np.float32)
    with torch.no_grad():
        for c0 in range(0, ys.shape[0], chunk_pixels):
            c1 = min(ys.shape[0], c0 + chunk_pixels)
            ty, tx = torch.from_numpy(ys[c0:c1]), torch.from_numpy(xs[c0:c1])
            dist = nlm_color_distance(img, ty, tx, fcfg) if fcfg.variant == "nlm" else None
            th = torch.from_numpy(np.ascontiguousarray(theta[c0:c1], np.float32))
            out[c0:c1] = filter_pixels(img, ty, tx, th, fcfg, color_dist=dist).numpy()
    return out


def score_pixels(border: int, height: int, width: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(ys, xs) int64 of the scored sub-grid: rows/columns border, border + stride, ... inside the crop."""
    gy = np.arange(border, height - border, stride)
    gx = np.arange(border, width - border, stride)
    if gy.size == 0 or gx.size == 0:
        raise UsageError(f"--border {border} leaves no pixels of a {height}x{width} image")
    yy, xx = np.meshgrid(gy, gx, indexing="ij")
    return yy.reshape(-1).astype(np.int64), xx.reshape(-1).astype(np.int64)


def _relmse(pred: np.ndarray, ref: np.ndarray, eps: float) -> float:
    """Mean over pixels and channels, pred/ref (N, 3); the same formula as lbf.metrics.relmse."""
    x, r = pred.astype(np.float64), ref.astype(np.float64)
    return float(np.mean((x - r) ** 2 / (r * r + eps)))


# --- the table ---------------------------------------------------------------------------------------------------

def _read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    from lbf.fsutil import atomic_path

    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=RESULT_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text.getvalue())


def evaluate_image(cfg: OracleConfig, scene: Any, spp: int, denoisers: dict[str, Any], todo: set[str],
                   ref_b: np.ndarray | None, second: Any = None, fit_with: Sequence[Any] = ()) -> list[dict[str, Any]]:
    """Rows (RESULT_FIELDS) of every method in ``todo`` on one (scene, spp); ``second``: the same scene's
    entry in the --second-input dataset (scored in relmse_x); ``fit_with``: its entries in the --fit-inputs
    datasets (more realisations the θ is fitted to)."""
    from lbf import exr
    from lbf.features import prepare_inputs

    buffers = exr.read_buffers(scene.buffer_path(spp))
    buffers_x = exr.read_buffers(second.buffer_path(spp)) if second is not None else None
    ref_a = exr.read_reference(scene.reference_path).mean
    h, w = ref_a.shape[:2]
    ys, xs = score_pixels(cfg.border, h, w, cfg.stride)
    crop = (slice(cfg.border, h - cfg.border), slice(cfg.border, w - cfg.border))
    eps = cfg.loss_epsilon
    rows = []

    def row(method: str, at: np.ndarray, full: np.ndarray | None, seconds: float, at_x: np.ndarray | None = None,
            **fit: Any) -> dict[str, Any]:
        return {"scene": scene.id, "family": scene.family, "spp": spp, "method": method,
                "relmse_a": _relmse(at, ref_a[ys, xs], eps),
                "relmse_b": "" if ref_b is None else _relmse(at, ref_b[ys, xs], eps),
                "relmse_a_full": "" if full is None else _relmse(full[crop].reshape(-1, 3),
                                                                ref_a[crop].reshape(-1, 3), eps),
                "relmse_x": "" if at_x is None else _relmse(at_x, ref_a[ys, xs], eps),
                "loss_start": fit.get("loss_start", ""), "loss_end": fit.get("loss_end", ""),
                "iterations": fit.get("iterations", ""), "seconds": round(seconds, 3)}

    for name in BASE_METHODS:
        if name in todo:
            t0 = time.perf_counter()
            img = np.asarray(denoisers[name].denoise(buffers), np.float32)
            seconds = time.perf_counter() - t0
            img_x = None if buffers_x is None else np.asarray(denoisers[name].denoise(buffers_x), np.float32)
            rows.append(row(name, img[ys, xs], img, seconds, None if img_x is None else img_x[ys, xs]))
    inputs = inputs_x = None
    for variant in cfg.variants:
        name = f"oracle-{variant}"
        if name not in todo:
            continue
        if inputs is None:
            inputs = [prepare_inputs(buffers)] + [prepare_inputs(exr.read_buffers(e.buffer_path(spp)))
                                                  for e in fit_with]
        fcfg = FilterConfig(radius=cfg.radius, variant=variant,
                            color_distance=cfg.color_distance if variant != "nlm" else "linear")
        t0 = time.perf_counter()
        fit = fit_theta(inputs, ref_a, ys, xs, fcfg, fixed_theta(variant, cfg.nlm_start),
                        FitSettings(cfg.iterations, cfg.lr, eps, cfg.chunk_pixels))
        seconds = time.perf_counter() - t0
        at_x = None
        if buffers_x is not None:
            inputs_x = prepare_inputs(buffers_x) if inputs_x is None else inputs_x
            at_x = apply_theta(inputs_x, ys, xs, fit.theta, fcfg, cfg.chunk_pixels)
        rows.append(row(name, fit.output, None, seconds, at_x, loss_start=float(fit.loss_start.mean()),
                        loss_end=float(fit.loss.mean()), iterations=cfg.iterations))
    return rows


def run(cfg: OracleConfig, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Compute every missing row of OUT/results.csv (a rerun with the same settings resumes)."""
    from lbf import exr
    from lbf.dataset import load_manifest
    from lbf.methods import create_method

    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    cpath = out / "config.json"
    if cpath.exists():
        saved = load_config(cpath, OracleConfig)
        check_same_config(config_to_dict(saved), config_to_dict(cfg), RERUN_FIELDS, str(out))
    save_config(cpath, cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    manifest = load_manifest(cfg.data)
    scenes = [s for s in manifest.scenes if not cfg.scenes or s.id in cfg.scenes]
    missing = sorted(set(cfg.scenes) - {s.id for s in manifest.scenes})
    if missing:
        raise UsageError(f"--scenes: {', '.join(missing)} not in {cfg.data}")
    def same_scenes(folder: str, flag: str) -> dict[str, Any]:
        by_id = {s.id: s for s in load_manifest(folder).scenes}
        for s in scenes:
            t = by_id.get(s.id)
            if t is None or t.seed != s.seed or not set(cfg.spp) <= set(t.spp):
                raise UsageError(f"{flag} {folder}: no scene {s.id} with seed {s.seed} and levels "
                                 f"{' '.join(map(str, cfg.spp))} (make it with lbf datagen --references-from "
                                 f"{cfg.data} --noise-seed K and the same scene flags)")
        return by_id

    second = same_scenes(cfg.second_input, "--second-input") if cfg.second_input else {}
    fit_with = [same_scenes(f, "--fit-inputs") for f in cfg.fit_inputs]
    rpath = out / "results.csv"
    rows = _read_rows(rpath)
    done = {(r["scene"], int(r["spp"]), r["method"]) for r in rows}
    methods = BASE_METHODS + tuple(f"oracle-{v}" for v in cfg.variants)
    lbf_opts = {"model": cfg.model} if cfg.model else {}
    denoisers = {"noisy": create_method("noisy"), "cbf": create_method("cbf"), "lbf": create_method("lbf", **lbf_opts),
                 "oidn": create_method("oidn")}
    for spp in cfg.spp:
        for scene in scenes:
            todo = {m for m in methods if (scene.id, spp, m) not in done}
            if not todo:
                continue
            ref_b = None
            if cfg.second_reference:
                ref_b = exr.read_reference(Path(cfg.second_reference) / scene.id / "reference.exr").mean
            t0 = time.perf_counter()
            new = evaluate_image(cfg, scene, spp, denoisers, todo, ref_b, second.get(scene.id),
                                 [f[scene.id] for f in fit_with])
            rows += new
            _write_rows(rpath, rows)
            if cfg.progress:
                log(f"{scene.id} @ {spp} spp: " + "  ".join(
                    f"{r['method']} {float(r['relmse_a']):.4f}" for r in new) + f"  ({time.perf_counter() - t0:.0f} s)")
    return rows


def _geomean(values: list[float]) -> float:
    return float(np.exp(np.mean(np.log(values)))) if values else math.nan


def summary_markdown(rows: list[dict[str, Any]], column: str = "relmse_b", methods: tuple[str, ...] | None = None,
                     peer: str = "oidn") -> str:
    """One markdown table per spp: scene rows x method columns of ``column``, then the geometric mean
    over scenes of each method's ratio to ``peer`` (only scenes where both have a value)."""
    table: dict[tuple[int, str, str], float] = {}
    for r in rows:
        if r.get(column, "") != "":
            table[(int(r["spp"]), r["scene"], r["method"])] = float(r[column])
    if methods is None:
        seen = list(dict.fromkeys(r["method"] for r in rows))
        methods = tuple(m for m in BASE_METHODS + ("oracle-bilateral", "oracle-nlm") if m in seen)
    parts = []
    for spp in sorted({k[0] for k in table}):
        scenes = sorted({k[1] for k in table if k[0] == spp})
        lines = [f"{spp} spp, {column}", "", "| scene | " + " | ".join(methods) + " |",
                 "|---" * (len(methods) + 1) + "|"]
        for s in scenes:
            cells = [f"{table[(spp, s, m)]:.4f}" if (spp, s, m) in table else "–" for m in methods]
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
        ratios = []
        for m in methods:
            vals = [table[(spp, s, m)] / table[(spp, s, peer)] for s in scenes
                    if (spp, s, m) in table and (spp, s, peer) in table]
            ratios.append(f"{_geomean(vals):.3f} ({len(vals)})" if vals else "–")
        lines.append(f"| geo-mean ratio to {peer} | " + " | ".join(ratios) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lbf.train.oracle", description=(
        "Fit per-pixel filter parameters to the reference (the oracle-theta ceiling) and score them beside "
        "noisy, fixed-theta CBF, the shipped LBF and OIDN."))
    p.add_argument("--config", type=Path, help="JSON file with OracleConfig fields; flags given override it")
    p.add_argument("--table-only", action="store_true", help="print the tables of OUT/results.csv and exit")
    add_config_arguments(p, OracleConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    base = load_config(args.config, OracleConfig) if args.config else None
    cfg = config_from_args(OracleConfig, args, base)
    rows = _read_rows(Path(cfg.out) / "results.csv") if args.table_only else run(cfg)
    for column in ("relmse_a", "relmse_b", "relmse_x"):
        if any(r.get(column, "") != "" for r in rows):
            print(summary_markdown(rows, column))
    return 0


if __name__ == "__main__":
    sys.exit(run_cli("oracle", main, None))
