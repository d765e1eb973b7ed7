"""The training loop: relative-MSE through the differentiable filter into the per-pixel MLP.

The run folder is the unit of work::

    RUN/config.json            the TrainConfig (a rerun with a different one is refused)
    RUN/checkpoints/last.pt    model + optimiser + RNG state after the last finished epoch
    RUN/checkpoints/best.pt    the epoch with the lowest validation relMSE
    RUN/metrics.csv            one row per epoch
    RUN/loss.png               loss and validation curves
    RUN/skipped.txt            training items refused as bad data, by name

A rerun on an existing folder resumes after the last finished epoch, restoring
the RNG states, so an interrupted run loses at most one epoch and ends where
an uninterrupted one would.

Under torchrun every rank runs :func:`train`; rank 0 alone reads and writes the
run folder, validates and logs, the others train on their slices of each
global batch (lbf.train.distributed).
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from lbf import __version__
from lbf.config import ConfigError, check_same_config, config_from_dict, config_to_dict, load_config, save_config
from lbf.dataset import Manifest, load_manifest
from lbf.errors import DiskFullError, LbfError, UsageError, is_disk_full
from lbf.filter.config import FilterConfig
from lbf.fsutil import folder_lock
from lbf.model import LBFNet
from lbf.train import distributed
from lbf.train.checkpoint import (CheckpointError, check_resumable, config_digest, load_checkpoint, save_checkpoint,
                                  write_bytes_atomic)
from lbf.train.config import RESUMABLE_FIELDS, TrainConfig, resolved_color_distance
from lbf.train.distributed import DistContext
from lbf.train.data import (TrainingImage, cache_dir_for, extra_images, fit_standardisation, load_images,
                             split_scenes)

METRIC_FIELDS = ("epoch", "train_loss", "val_relmse", "val_psnr", "val_ssim", "epoch_seconds", "pixels_per_second",
                 "grad_norm_max", "clipped_steps", "val_relmse_geo")
#: Lock file in the run folder while an ``lbf train`` writes it.
LOCK_NAME = ".train.lock"


class NonFiniteTraining(LbfError):
    """A step's loss or gradient is NaN/Inf; the step was not applied. The message names the batch's images."""


def filter_config_of(cfg: TrainConfig) -> FilterConfig:
    return FilterConfig(radius=cfg.radius, variant=cfg.variant, color_coefficient=cfg.color_coefficient,
                        color_distance=resolved_color_distance(cfg), spatial=cfg.spatial,
                        exponent_cutoff=cfg.exponent_cutoff, albedo_demodulation=cfg.albedo_demodulation,
                        color_guard_radius=cfg.color_guard_radius if cfg.variant == "bilateral_color" else 0,
                        color_guard_threshold=cfg.color_guard_threshold, color_guard_source=cfg.color_guard_source,
                        color_guard_floor=cfg.color_guard_floor, noisy_blend=cfg.noisy_blend,
                        output_spike_ddof=cfg.output_spike_ddof,
                        output_spike_min_neighbours=cfg.output_spike_min_neighbours,
                        output_spike_space=cfg.output_spike_space)


@contextlib.contextmanager
def naming_full_disk(path: Path) -> Iterator[None]:
    """Turn a 'no space left' OSError inside the block into DiskFullError naming ``path``."""
    try:
        yield
    except OSError as exc:
        if is_disk_full(exc):
            raise DiskFullError(path) from exc
        raise


@dataclass(frozen=True)
class RunPaths:
    """The files of a run folder (module doc)."""

    run: Path

    @property
    def config(self) -> Path:
        return self.run / "config.json"

    @property
    def last(self) -> Path:
        return self.run / "checkpoints" / "last.pt"

    @property
    def best(self) -> Path:
        return self.run / "checkpoints" / "best.pt"

    @property
    def metrics(self) -> Path:
        return self.run / "metrics.csv"

    @property
    def plot(self) -> Path:
        return self.run / "loss.png"

    @property
    def skipped(self) -> Path:
        return self.run / "skipped.txt"


@dataclass
class TrainData:
    """The loaded images of a run: training and validation (scene, spp) items, and the refused ones by name."""

    train_ids: list[str]
    val_ids: list[str]
    train_images: list[TrainingImage]
    val_images: list[TrainingImage]
    problems: list[str]


@dataclass
class TrainState:
    """What an epoch changes: the net, its optimiser, the pixel-sampling RNG, the finished epochs' rows."""

    net: LBFNet
    opt: torch.optim.Optimizer
    rng: np.random.Generator
    epoch: int = 0  # last finished epoch
    best: float = math.inf
    rows: list[dict[str, Any]] = field(default_factory=list)
    #: What the steps call: DistributedDataParallel(net) under torchrun, else None (the net itself).
    model: Any = None


@dataclass
class EpochResult:
    """What one epoch's steps measured."""

    losses: list[float]
    grad_norm_max: float
    clipped_steps: int
    seconds: float


def relmse_loss(pred: torch.Tensor, ref: torch.Tensor, eps: float) -> torch.Tensor:
    """Mean over pixels and channels of (pred-ref)^2/(ref^2+eps); pred, ref (N, 3)."""
    return ((pred - ref) ** 2 / (ref * ref + eps)).mean()


def weighted_relmse_loss(pred: torch.Tensor, ref: torch.Tensor, eps: float, weight: torch.Tensor) -> torch.Tensor:
    """Mean over pixels and channels of weight * (pred-ref)^2/(ref^2+eps); pred, ref (N, 3), weight (N,)."""
    return ((pred - ref) ** 2 / (ref * ref + eps) * weight[:, None]).mean()


class _ImageBank:
    """Training images as tensors, grouped by spp so each spp level is drawn equally often."""

    def __init__(self, images: list[TrainingImage], fcfg: FilterConfig, cfg: TrainConfig | None = None):
        from lbf.filter.torch_filter import image_tensors
        from lbf.train.data import reference_weights

        self.images = images
        self.tensors = [image_tensors(im.inputs, torch.float32, fcfg) for im in images]
        self.secondary = [torch.from_numpy(im.inputs.secondary.reshape(-1, im.inputs.secondary.shape[-1]))
                          for im in images]
        self.reference = [torch.from_numpy(im.reference.reshape(-1, 3)) for im in images]
        # --ref-noise-weight: per-pixel weights scaled to mean 1 over each image (an image whose reference is
        # noisy everywhere under 'mask' contributes nothing), so the loss keeps its scale; None: unweighted
        self.weights: list[torch.Tensor] | None = None
        mode = "none" if cfg is None else cfg.ref_noise_weight
        if mode != "none":
            self.weights = []
            for im in images:
                w = reference_weights(im.reference, im.reference_var, mode, cfg.ref_noise_target,
                                      cfg.loss_epsilon).reshape(-1).astype(np.float64)
                m = w.mean()
                self.weights.append(torch.from_numpy((w / m if m > 0 else w).astype(np.float32)))
        # --image-weight: one loss factor per image (lbf.train.weighting)
        from lbf.train.data import cache_dir_for
        from lbf.train.weighting import image_weights

        mode = "none" if cfg is None else cfg.image_weight
        self.image_weight = image_weights(images, mode, fcfg.radius, 0.01 if cfg is None else cfg.loss_epsilon,
                                          None if cfg is None else cache_dir_for(cfg.data, cfg.cache),
                                          None if cfg is None else cfg.feature_config())
        self.by_spp: dict[int, list[int]] = {}
        for i, im in enumerate(images):
            self.by_spp.setdefault(im.spp, []).append(i)
        self.spp_levels = sorted(self.by_spp)

    def draw(self, rng: np.random.Generator, count: int) -> list[int]:
        levels = rng.choice(self.spp_levels, size=count)
        return [int(rng.choice(self.by_spp[int(s)])) for s in levels]


def _validate(net: LBFNet, images: list[TrainingImage], fcfg: FilterConfig) -> dict[str, float]:
    """Mean relMSE / PSNR / SSIM of the whole-image fast filter on the validation images."""
    from lbf import metrics
    from lbf.filter.fast import apply_filter
    from lbf.inference.method import spikes_removed

    if not images:
        return {"val_relmse": math.nan, "val_psnr": math.nan, "val_ssim": math.nan, "val_relmse_geo": math.nan}
    rel, ps, ss = [], [], []
    net.eval()
    with torch.no_grad():
        for im in images:
            h, w = im.inputs.height, im.inputs.width
            theta = net(torch.from_numpy(im.inputs.secondary.reshape(h * w, -1))).numpy().reshape(h, w, -1)
            out = spikes_removed(apply_filter(im.inputs, np.ascontiguousarray(theta, np.float32), fcfg), fcfg,
                                 im.inputs.features)
            rel.append(metrics.relmse(out, im.reference))
            ps.append(metrics.psnr(out, im.reference))
            ss.append(metrics.ssim(out, im.reference))
    net.train()
    return {"val_relmse": float(np.mean(rel)), "val_psnr": float(np.mean(ps)), "val_ssim": float(np.mean(ss)),
            "val_relmse_geo": float(np.exp(np.mean(np.log(np.maximum(rel, 1e-12)))))}


def _write_metrics(path: Path, rows: list[dict[str, Any]]) -> None:
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=METRIC_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(path, text.getvalue().encode())


def _plot(path: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [int(r["epoch"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(ep, [float(r["train_loss"]) for r in rows], "o-", label="train loss (relMSE, sampled pixels)")
    ax.plot(ep, [float(r["val_relmse"]) for r in rows], "s-", label="validation relMSE (whole images)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("relMSE (eps 0.01)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png")
    plt.close(fig)
    write_bytes_atomic(path, png.getvalue())


# --- set-up and resume -------------------------------------------------------------------------------------------

#: What a run folder whose config.json lacks a field was trained with: the linear colour term (auto now means
#: compressed), no albedo demodulation, no colour-weight floor, no colour guard, no prefiltered colour guide, the
#: output spike test on the output itself.
BEFORE_THE_OPTION: dict[str, Any] = {"color_distance": "linear", "albedo_demodulation": False,
                                     "color_weight_floor": 0.0, "color_guard_radius": 0, "color_guide": False,
                                     "output_spike_space": "output"}


def check_run_folder(cfg: TrainConfig) -> RunPaths:
    """Refuse an ``--out`` that cannot be this run's folder (a file, or a folder of another config)."""
    paths = RunPaths(Path(cfg.out))
    if paths.run.exists() and not paths.run.is_dir():
        raise UsageError(f"--out {paths.run}: exists and is not a folder (the run folder holds config.json, "
                         f"checkpoints/, metrics.csv)")
    if paths.config.exists():
        saved = load_config(paths.config, TrainConfig)
        written = json.loads(paths.config.read_text())
        # a run from before an option was trained as that option's absence (not as its default now)
        saved = dataclasses.replace(saved, **{k: v for k, v in BEFORE_THE_OPTION.items() if k not in written})
        check_same_config(config_to_dict(saved), config_to_dict(cfg), RESUMABLE_FIELDS, str(paths.run))
    return paths


def coarse_shutter(scene: Any) -> bool:
    """True for a scene whose renders integrated the shutter at fewer instants than its reference has samples
    (manifest ``params.time_strata`` > 1 and < ``ref_spp``): motion scenes rendered before lbf's datagen took one
    instant per sample pass, whose references carry a time-quadrature error that more samples do not remove."""
    strata = int(getattr(scene, "params", {}).get("time_strata", 1) or 1)
    return 1 < strata < int(getattr(scene, "ref_spp", 0) or 0)


def used_scene_ids(cfg: TrainConfig, manifest: Manifest, log: Callable[[str], None] | None = None) -> list[str]:
    """Ids of the dataset's scenes outside ``--exclude-families`` and without a coarse shutter (named via log)."""
    kept = [s for s in manifest.scenes if s.family not in cfg.exclude_families]
    coarse = [s.id for s in kept if coarse_shutter(s)]
    if coarse and log is not None:
        log(f"left out {len(coarse)} scene(s) whose shutter was integrated at too few instants (rendered before "
            f"the datagen fix; re-render them to use them): {' '.join(coarse)}")
    return [s.id for s in kept if s.id not in coarse]


def load_data(cfg: TrainConfig, manifest: Manifest, paths: RunPaths, log: Callable[[str], None],
              dctx: DistContext = DistContext()) -> TrainData:
    """Split the scenes, load every (scene, spp) item (refused ones go to skipped.txt by name).

    Under torchrun rank 0 builds the feature cache first and the other ranks read it
    after a barrier; rank 0 alone loads the validation images and writes skipped.txt.
    """
    train_ids, val_ids = split_scenes(used_scene_ids(cfg, manifest, log), cfg.val_scenes, cfg.seed)
    cache = cache_dir_for(cfg.data, cfg.cache)
    show = cfg.progress and dctx.is_rank0
    with dctx.rank0_first():  # the feature cache is built once, by rank 0
        train_images, problems = load_images(manifest, train_ids, cfg.spp, cache, show, cfg.feature_config())
        val_images, val_problems = (load_images(manifest, val_ids, cfg.spp, cache, show, cfg.feature_config())
                                    if dctx.is_rank0
                                    else ([], []))
    problems += val_problems
    for folder in cfg.extra_data:  # the same scenes from other datasets (e.g. adaptively sampled levels)
        extra = load_manifest(folder)
        with dctx.rank0_first():
            more, more_problems = extra_images(manifest, extra, train_ids, cfg.spp, cache, show, cfg.feature_config())
            more_val, more_val_problems = (extra_images(manifest, extra, val_ids, cfg.spp, cache, show,
                                                        cfg.feature_config())
                                           if dctx.is_rank0 else ([], []))
        train_images += more
        val_images += more_val
        problems += more_problems + more_val_problems
    if dctx.is_rank0:
        with naming_full_disk(paths.skipped):
            write_bytes_atomic(paths.skipped, "".join(p + "\n" for p in problems).encode())
    for p in problems:
        log(f"skipped: {p}")
    if not train_images:
        raise UsageError(f"{cfg.data}: no usable training images ({len(problems)} skipped, see {paths.skipped})")
    if cfg.val_max_images and len(val_images) > cfg.val_max_images:
        pick = np.random.default_rng(cfg.seed + 1).permutation(len(val_images))[: cfg.val_max_images]
        val_images = [val_images[i] for i in sorted(pick)]
    return TrainData(train_ids, val_ids, train_images, val_images, problems)


def fresh_state(cfg: TrainConfig, data: TrainData) -> TrainState:
    """A new net (standardisation fitted on the training images), its optimiser and the seeded RNGs."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    fcfg = filter_config_of(cfg)
    mean, std = fit_standardisation(data.train_images, seed=cfg.seed)
    extra = fcfg.theta_names[6:] or None
    floor = None
    if cfg.color_weight_floor > 0 and cfg.variant == "bilateral_color":  # its 7th θ is the colour weight
        floor = [0.0] * fcfg.num_theta
        floor[6] = float(cfg.color_weight_floor)
    net = LBFNet(n_inputs=len(cfg.feature_config().feature_names), hidden=tuple(cfg.hidden), n_outputs=fcfg.num_theta,
                 feature_mean=mean, feature_std=std, extra_theta=extra, theta_floor=floor)
    return TrainState(net, torch.optim.Adam(net.parameters(), lr=cfg.lr), rng)


def resumed_state(cfg: TrainConfig, paths: RunPaths) -> TrainState:
    """The state saved in ``checkpoints/last.pt`` (CheckpointError names the file if it is unusable)."""
    ckpt, rows = read_resume_checkpoint(cfg, paths)
    return state_from_checkpoint(cfg, ckpt, rows)


def read_resume_checkpoint(cfg: TrainConfig, paths: RunPaths) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """``checkpoints/last.pt`` checked against ``cfg``, and its metrics rows (rank 0's part of a resume)."""
    ckpt = load_checkpoint(paths.last)
    check_resumable(ckpt, str(paths.last))
    try:
        saved_cfg = config_to_dict(config_from_dict(TrainConfig, dict(ckpt["train_config"])))
    except ConfigError as exc:
        raise CheckpointError(f"{paths.last}: its train_config does not fit this code ({exc})") from None
    check_same_config(saved_cfg, config_to_dict(cfg), RESUMABLE_FIELDS, str(paths.last))
    if "metrics_history" in ckpt:
        rows = [dict(r) for r in ckpt["metrics_history"]]
    else:  # format 1: the rows live only in metrics.csv
        rows = _read_metrics_csv(paths.metrics, int(ckpt["epoch"]))
    return ckpt, rows


def state_from_checkpoint(cfg: TrainConfig, ckpt: dict[str, Any], rows: list[dict[str, Any]]) -> TrainState:
    """The net, optimiser and RNG states of a checked checkpoint (every rank builds its own from rank 0's)."""
    net = LBFNet.from_checkpoint(ckpt)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    ts = ckpt["training_state"]
    opt.load_state_dict(ts["optimizer"])
    torch.set_rng_state(ts["torch_rng"])
    rng = np.random.default_rng(cfg.seed)
    rng.bit_generator.state = ts["numpy_rng"]
    return TrainState(net, opt, rng, int(ckpt["epoch"]), float(ckpt["best_val_relmse"]), rows)


def _read_metrics_csv(path: Path, upto_epoch: int) -> list[dict[str, Any]]:
    """Rows of metrics.csv up to ``upto_epoch`` as numbers (only for resuming format-1 checkpoints)."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = [{k: (int(v) if k in ("epoch", "clipped_steps") else float(v)) for k, v in r.items() if v not in ("", None)}
                for r in csv.DictReader(f)]
    return [r for r in rows if r["epoch"] <= upto_epoch]


# --- one epoch ---------------------------------------------------------------------------------------------------

def _names(bank: "_ImageBank", idxs: list[int]) -> str:
    return ", ".join(f"{bank.images[i].scene_id} @ {bank.images[i].spp} spp" for i in dict.fromkeys(idxs))


def train_step(state: TrainState, bank: "_ImageBank", cfg: TrainConfig, fcfg: FilterConfig,
               per_image: int, dctx: DistContext = DistContext()) -> tuple[float, float]:
    """One optimiser step on a fresh batch; returns (loss, gradient norm before clipping).

    Under torchrun every rank draws the same global batch and keeps its disjoint slice
    of each image's pixels; the loss returned is the global batch's (a mean over the
    ranks), so every rank sees the same loss and, after DDP's averaging, the same
    gradient norm. A NaN/Inf loss or gradient raises NonFiniteTraining (on every rank)
    before the parameters change.
    """
    from lbf.filter.torch_filter import filter_pixels_batch

    state.opt.zero_grad(set_to_none=True)
    model = state.net if state.model is None else state.model
    idxs = bank.draw(state.rng, cfg.images_per_batch)
    flats, yss, xss, thetas = [], [], [], []
    for idx in idxs:
        im = bank.images[idx]
        flat = torch.from_numpy(state.rng.integers(0, im.inputs.height * im.inputs.width, per_image))
        flat = distributed.shared_pixels(dctx, flat)  # this rank's disjoint slice of the draw
        flats.append(flat)
        yss.append(flat // im.inputs.width)
        xss.append(flat % im.inputs.width)
        thetas.append(model(bank.secondary[idx][flat]))
    # one filter call for the whole batch: its images' pixels share the threads (lbf._parallel.run_many)
    preds = filter_pixels_batch([bank.tensors[idx] for idx in idxs], yss, xss, thetas, fcfg)
    total = torch.zeros(())
    for idx, flat, pred in zip(idxs, flats, preds):
        if bank.weights is None:
            loss_i = relmse_loss(pred, bank.reference[idx][flat], cfg.loss_epsilon)
        else:
            loss_i = weighted_relmse_loss(pred, bank.reference[idx][flat], cfg.loss_epsilon, bank.weights[idx][flat])
        loss_i = loss_i * (dctx.loss_weight(per_image) * bank.image_weight[idx])
        total = total + loss_i / cfg.images_per_batch
    loss = dctx.mean(float(total.detach()))  # the global batch's loss (this rank's own without torchrun)
    if not math.isfinite(loss):
        raise NonFiniteTraining(f"loss is {loss} on the batch of images {_names(bank, idxs)}; the step was not taken")
    total.backward()
    limit = cfg.grad_clip if cfg.grad_clip > 0 else math.inf
    norm = float(torch.nn.utils.clip_grad_norm_(state.net.parameters(), limit))
    if not math.isfinite(norm):
        raise NonFiniteTraining(f"gradient norm is {norm} on the batch of images {_names(bank, idxs)}; "
                                f"the step was not taken")
    state.opt.step()
    return loss, norm


def learning_rate(cfg: TrainConfig, epoch: int, step: int) -> float:
    """Learning rate of step ``step`` (0-based) of epoch ``epoch`` (1-based) under ``cfg.lr_schedule``.

    cosine: lr · (f + (1 − f)·(1 + cos(π·t))/2), t = (global step) / (epochs · steps − 1), f = lr_min_factor,
    so the first step uses --lr and the last step of --epochs uses --lr · f. A function of the step alone,
    so a resumed run gets the same rates (raising --epochs on resumption stretches the rest of the curve).
    """
    if cfg.lr_schedule == "constant":
        return cfg.lr
    total = max(1, cfg.epochs * cfg.steps_per_epoch - 1)
    t = min(1.0, ((epoch - 1) * cfg.steps_per_epoch + step) / total)
    f = cfg.lr_min_factor
    return cfg.lr * (f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * t)))


def train_epoch(state: TrainState, bank: "_ImageBank", cfg: TrainConfig, epoch: int,
                dctx: DistContext = DistContext()) -> EpochResult:
    """``cfg.steps_per_epoch`` steps; NonFiniteTraining says which epoch and step failed."""
    from tqdm import tqdm

    fcfg = filter_config_of(cfg)
    per_image = cfg.batch_pixels // cfg.images_per_batch
    t0 = time.perf_counter()
    losses, norm_max, clipped = [], 0.0, 0
    bar = tqdm(range(cfg.steps_per_epoch), desc=f"epoch {epoch}/{cfg.epochs}", unit="step",
               disable=not (cfg.progress and dctx.is_rank0), leave=False)
    for step in bar:
        lr = learning_rate(cfg, epoch, step)
        for group in state.opt.param_groups:
            group["lr"] = lr
        try:
            loss, norm = train_step(state, bank, cfg, fcfg, per_image, dctx)
        except NonFiniteTraining as exc:
            raise NonFiniteTraining(f"epoch {epoch} step {step + 1}: {exc} (the run folder keeps epoch "
                                    f"{state.epoch}; lower --lr or --grad-clip, or check those images)") from None
        losses.append(loss)
        norm_max = max(norm_max, norm)
        clipped += int(cfg.grad_clip > 0 and norm > cfg.grad_clip)
        bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}",
                        px_s=f"{len(losses) * per_image * cfg.images_per_batch / (time.perf_counter() - t0):.0f}")
    bar.close()
    return EpochResult(losses, norm_max, clipped, time.perf_counter() - t0)


def epoch_row(cfg: TrainConfig, epoch: int, result: EpochResult, val: dict[str, float],
              seconds: float) -> dict[str, Any]:
    """The metrics.csv row of an epoch (plain floats and ints)."""
    pixels = cfg.steps_per_epoch * (cfg.batch_pixels // cfg.images_per_batch) * cfg.images_per_batch
    return {"epoch": epoch, "train_loss": float(np.mean(result.losses)), **val, "epoch_seconds": seconds,
            "pixels_per_second": pixels / result.seconds, "grad_norm_max": result.grad_norm_max,
            "clipped_steps": result.clipped_steps}


# --- checkpoints and metrics -------------------------------------------------------------------------------------

def checkpoint_payload(cfg: TrainConfig, state: TrainState) -> dict[str, Any]:
    """Everything a checkpoint holds after ``state.epoch`` (lbf.train.checkpoint module doc)."""
    fcfg = filter_config_of(cfg)
    cfg_dict = config_to_dict(cfg)
    return {**state.net.to_checkpoint(), "filter_config": dataclasses.asdict(fcfg),
            "feature_config": dataclasses.asdict(cfg.feature_config()),
            "feature_names": list(cfg.feature_config().feature_names), "theta_names": list(fcfg.theta_names),
            "train_config": cfg_dict, "train_config_digest": config_digest(cfg_dict, RESUMABLE_FIELDS),
            "lbf_version": __version__, "epoch": state.epoch, "best_val_relmse": state.best,
            "metrics": dict(state.rows[-1]), "metrics_history": [dict(r) for r in state.rows],
            "training_state": {"optimizer": state.opt.state_dict(), "torch_rng": torch.get_rng_state(),
                               "numpy_rng": state.rng.bit_generator.state}}


def write_records(paths: RunPaths, rows: list[dict[str, Any]]) -> None:
    """metrics.csv and loss.png from the rows (rewritten whole, atomically)."""
    _write_metrics(paths.metrics, rows)
    _plot(paths.plot, rows)


def save_epoch(paths: RunPaths, cfg: TrainConfig, state: TrainState, is_best: bool) -> None:
    """Write best.pt (if this epoch is the best), then last.pt, then metrics.csv and loss.png.

    last.pt carries every metrics row, so a write that fails after it loses nothing on
    resume; best.pt goes first so last.pt never claims a best epoch best.pt lacks.
    """
    payload = checkpoint_payload(cfg, state)
    if is_best:
        save_checkpoint(paths.best, payload)
    save_checkpoint(paths.last, payload)
    write_records(paths, state.rows)


# --- the driver --------------------------------------------------------------------------------------------------

def train(cfg: TrainConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train (or resume) the run in ``cfg.out``; returns a summary dict.

    Nothing is written to the run folder until its config, dataset and images check
    out; config.json is written once the run starts. Raises LbfError subclasses for
    what a user can fix (flags, data, a full disk, a busy folder, a NaN step).

    Under torchrun every rank calls this; rank 0 alone checks, locks, reads and writes
    the run folder, and the resume state is broadcast from it (lbf.train.distributed).
    """
    cfg.validate()
    dctx = distributed.setup_from_env()
    cfg = distributed.with_world_size(cfg, dctx)
    if not dctx.is_rank0:
        log = distributed.quiet
    paths = check_run_folder(cfg) if dctx.is_rank0 else RunPaths(Path(cfg.out))
    manifest = load_manifest(cfg.data)
    cfg.validate(scene_count=len(used_scene_ids(cfg, manifest)))
    dctx.check_batch(cfg.batch_pixels // cfg.images_per_batch)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    lock = folder_lock(paths.run, LOCK_NAME, "'lbf train'") if dctx.is_rank0 else contextlib.nullcontext()
    with lock:
        if dctx.is_rank0:
            check_run_folder(cfg)  # again under the lock: another run may have started this folder meanwhile
        data = load_data(cfg, manifest, paths, log, dctx)
        resume = dctx.broadcast(read_resume_checkpoint(cfg, paths) if dctx.is_rank0 and paths.last.exists()
                                else None)
        if resume is not None:
            state = state_from_checkpoint(cfg, *resume)
            log(f"resuming {paths.run} after epoch {state.epoch}")
        else:
            state = fresh_state(cfg, data)
            const = [n for n, c in zip(cfg.feature_config().feature_names, state.net.constant_features().tolist()) if c]
            if const:
                log(f"constant over the training images, so not an input of the network: {', '.join(const)}")
        if dctx.is_rank0:
            with naming_full_disk(paths.config):
                save_config(paths.config, cfg)
            if state.rows:
                write_records(paths, state.rows)  # repairs a metrics.csv whose write failed after the checkpoint
        run_epochs(cfg, paths, data, state, log, dctx)
    dctx.barrier()  # every rank returns once rank 0 has written the last epoch
    return {"run": str(paths.run), "epochs": cfg.epochs, "rank": dctx.rank, "world_size": dctx.world_size,
            "best_val_relmse": state.best, "skipped": data.problems,
            "metrics": state.rows[-1] if state.rows else None}


def run_epochs(cfg: TrainConfig, paths: RunPaths, data: TrainData, state: TrainState,
               log: Callable[[str], None], dctx: DistContext = DistContext()) -> None:
    """Epochs ``state.epoch + 1 .. cfg.epochs``, each validated and saved (by rank 0) before the next."""
    fcfg = filter_config_of(cfg)
    state.model = dctx.wrap(state.net)  # DistributedDataParallel under torchrun: gradients averaged over ranks
    bank = _ImageBank(data.train_images, fcfg, cfg)
    per_image = cfg.batch_pixels // cfg.images_per_batch
    log(f"training on {len(data.train_images)} images ({len(data.train_ids)} scenes x spp {bank.spp_levels}), "
        f"validating on {len(data.val_images)}; {cfg.epochs} epochs x {cfg.steps_per_epoch} steps x "
        f"{per_image * cfg.images_per_batch} px")
    for epoch in range(state.epoch + 1, cfg.epochs + 1):
        t0 = time.perf_counter()
        result = train_epoch(state, bank, cfg, epoch, dctx)
        if not dctx.is_rank0:
            state.epoch = epoch
            continue  # rank 0 alone validates and writes
        val = _validate(state.net, data.val_images, fcfg)
        row = epoch_row(cfg, epoch, result, val, time.perf_counter() - t0)
        # Without validation scenes the training loss picks the best epoch.
        key = "val_relmse_geo" if cfg.select_by == "geo" else "val_relmse"
        criterion = row["train_loss"] if math.isnan(val[key]) else val[key]
        is_best = criterion < state.best
        state.best = min(state.best, criterion)
        state.epoch = epoch
        state.rows.append(row)
        save_epoch(paths, cfg, state, is_best)
        clip_note = (f"  gradient clipped on {result.clipped_steps}/{cfg.steps_per_epoch} steps "
                     f"(max norm {result.grad_norm_max:.3g} > {cfg.grad_clip:g})" if result.clipped_steps else "")
        log(f"epoch {epoch}: train {row['train_loss']:.4f}  val relMSE {val['val_relmse']:.4f} "
            f"(geo {val['val_relmse_geo']:.5f})  "
            f"PSNR {val['val_psnr']:.2f}  SSIM {val['val_ssim']:.4f}  ({row['epoch_seconds']:.0f} s){clip_note}")
