"""The training stage's configuration: every field is an ``lbf train`` flag, saved as RUN/config.json."""
from __future__ import annotations

from dataclasses import dataclass, field

from lbf.errors import UsageError
from lbf.features.config import MAX_CONTEXT_RADIUS
from lbf.filter.config import COLOR_DISTANCES, OUTPUT_SPIKE_SPACES

# Fields that may differ when resuming a run folder (everything else must match the saved config).
RESUMABLE_FIELDS = ("epochs", "threads", "cache", "progress", "world_size")
#: Default --grad-clip: see docs/training.md ("Gradient clipping") for how it was chosen.
GRAD_CLIP_DEFAULT = 0.1


def _h(text: str, **extra) -> dict:
    return {"help": text, **extra}


@dataclass(frozen=True)
class TrainConfig:
    data: str = field(default="data/train", metadata=_h("dataset folder made by 'lbf datagen'"))
    extra_data: tuple[str, ...] = field(default=(), metadata=_h(
        "more dataset folders of --data's scenes (same ids and seeds, e.g. adaptively sampled levels made with "
        "'lbf datagen --references-from DATA --adaptive lbf'): their images of the training and validation scenes "
        "are added at the --spp levels each one has, so a scene stays on one side of the split"))
    out: str = field(default="runs/default", metadata=_h("run folder (the unit of work; reruns resume it)"))
    spp: tuple[int, ...] = field(default=(4, 8, 16, 32),
                                 metadata=_h("spp levels to train on, sampled in equal proportion"))
    exclude_families: tuple[str, ...] = field(default=(), metadata=_h(
        "scene families of the dataset not to train or validate on (scenes whose shutter was integrated at fewer "
        "instants than their reference has samples, i.e. motion scenes rendered before the fix, are always left "
        "out and named; docs/training.md)"))
    val_scenes: int = field(default=8, metadata=_h("scenes held out for validation (chosen by seed)"))
    epochs: int = field(default=30, metadata=_h("training epochs (may be raised when resuming)"))
    steps_per_epoch: int = field(default=100, metadata=_h("optimiser steps per epoch"))
    batch_pixels: int = field(default=4096, metadata=_h("pixels per optimiser step"))
    images_per_batch: int = field(default=8, metadata=_h("images (scene, spp) each step's pixels come from"))
    lr: float = field(default=1e-2, metadata=_h("Adam learning rate"))
    lr_schedule: str = field(default="cosine", metadata=_h(
        "learning-rate schedule over the run's steps: constant, or cosine (from --lr down to --lr * --lr-min-factor "
        "at the last step of --epochs)", choices=("constant", "cosine")))
    lr_min_factor: float = field(default=0.05, metadata=_h("final learning rate of --lr-schedule cosine, as a "
                                                             "fraction of --lr"))
    hidden: tuple[int, ...] = field(default=(20,), metadata=_h("hidden layer sizes of the per-pixel MLP"))
    variant: str = field(default="bilateral_color", metadata=_h(
        "filter variant: colour term per pixel (bilateral), NL-means patch (nlm), or per pixel times a learned "
        "per-pixel weight (bilateral_color)", choices=("bilateral", "nlm", "bilateral_color")))
    color_distance: str = field(default="auto", metadata=_h(
        "what the bilateral colour term compares: the linear colour (the LBF paper's) or the compressed c/(1+c) "
        "with its variance mapped by the derivative (docs/filter.md; measured better, docs/benchmarks.md); auto: "
        "compressed for the bilateral variants, linear for nlm (whose patch distance is linear only)",
        choices=("auto", *COLOR_DISTANCES)))
    color_guide: bool = field(default=True, metadata=_h(
        "with the compressed distance (auto's for the bilateral variants): compare the NL-means prefiltered "
        "compressed colour instead (FilterConfig.color_distance compressed_prefiltered; docs/filter.md; measured "
        "better, docs/benchmarks.md \"the prefiltered colour guide\"); --no-color-guide: the plain compressed "
        "colour; other distances do not use it"))
    radius: int = field(default=27, metadata=_h("filter window radius r (window (2r+1)^2)"))
    loss_epsilon: float = field(default=0.01, metadata=_h("epsilon of the relative-MSE loss"))
    seed: int = field(default=0, metadata=_h("seed of the validation split, initialisation and pixel sampling"))
    cache: str = field(default="", metadata=_h("feature cache folder (default: DATA/.lbf_cache)"))
    threads: int = field(default=0, metadata=_h("torch threads (0: torch's default)"))
    val_max_images: int = field(default=0, metadata=_h("cap on validation images per epoch (0: all)"))
    grad_clip: float = field(default=GRAD_CLIP_DEFAULT,
                             metadata=_h("clip the gradient's L2 norm to this before each step (0: no clipping); "
                                         "clipped steps are counted in metrics.csv"))
    ref_noise_weight: str = field(default="none", metadata=_h(
        "weight each training pixel by how converged its reference is (relative standard error from the "
        "reference's variance, epsilon --loss-epsilon): none; mask (0 where the error > --ref-noise-target, else 1); "
        "soft (1 / (1 + (error / --ref-noise-target)^2)). Default none: soft did not help on validation (docs/training.md)",
        choices=("none", "mask", "soft")))
    ref_noise_target: float = field(default=0.05, metadata=_h(
        "reference relative standard error at which --ref-noise-weight masks a pixel (mask) or halves its weight (soft)"))
    image_weight: str = field(default="baseline", metadata=_h(
        "weight each training image's loss: none (as is), or baseline (divided by that image's relMSE under the "
        "fixed typical-θ filter, times their geometric mean: every image counts by its relative error, "
        "lbf.train.weighting)", choices=("none", "baseline")))
    select_by: str = field(default="geo", metadata=_h(
        "validation number that picks checkpoints/best.pt: mean (arithmetic mean of the images' relMSE) or geo "
        "(their geometric mean, which weights every image by its relative error)", choices=("mean", "geo")))
    preset: str = field(default="ours", metadata=_h(
        "pipeline preset: ours (the defaults) or paper (the LBF authors' released code: sets the preprocessing and "
        "filter fields below, which flags given with it override; docs/features.md and docs/filter.md, \"Presets\")",
        choices=("ours", "paper")))
    color_spike_test: str = field(default="mean_and_variance", metadata=_h(
        "pre-filter spike removal (lbf.features.config.FeatureConfig)", choices=("mean_and_variance", "variance")))
    spike_ddof: int = field(default=0, metadata=_h("pre-filter spike tests' std: 1/(n - ddof), 0 or 1"))
    mad: str = field(default="group", metadata=_h("MAD noise feature: group (ours) or per_channel (LBF authors)",
                                                  choices=("group", "per_channel")))
    prefilter_count_outside: bool = field(default=False, metadata=_h(
        "NL-means feature prefilter: count out-of-image positions in its window means (LBF authors)"))
    color_features: bool = field(default=False, metadata=_h(
        "give the network 6 colour-noise features besides the paper's 36 (42 inputs; docs/features.md, "
        "\"Colour features\")"))
    context_radius: int = field(default=0, metadata=_h(
        "R > 0: give the network the (2R+1)x(2R+1) box mean of each input too (twice the inputs; "
        "docs/features.md, \"Context features\"); 0: off"))
    spatial: str = field(default="pixel", metadata=_h(
        "filter's spatial term: pixel (pixel centres) or mean_position (mean sample positions; LBF authors)",
        choices=("pixel", "mean_position")))
    exponent_cutoff: float = field(default=30.0, metadata=_h(
        "filter weight 0 from this exponent on (87: none, the end of float32's normal range)"))
    color_coefficient: float = field(default=1.0 / 98.0, metadata=_h("lambda of the filter's colour term "
                                                                     "(1/98 ours, 0.01 the LBF authors' code)"))
    albedo_demodulation: bool = field(default=True, metadata=_h(
        "filter the colour divided by the pixel's prefiltered first-hit texture and multiply the output by it "
        "again (texture detail kept; docs/filter.md, \"Albedo demodulation\"; not in the LBF paper; "
        "--no-albedo-demodulation: the paper's filter)"))
    color_weight_floor: float = field(default=0.3, metadata=_h(
        "lower bound of bilateral_color's learned per-pixel colour weight (theta = floor + softplus), so the "
        "colour term keeps rejecting outliers where the network turns it down; 0: none; the other variants "
        "have no learned colour weight and do not use it"))
    color_guard_radius: int = field(default=6, metadata=_h(
        "raise bilateral_color's learned colour weight to >= 1 at pixels with a much brighter pixel within this "
        "radius (lbf.filter.color_guard, docs/filter.md); 0: off; the other variants do not use it"))
    color_guard_threshold: float = field(default=0.4, metadata=_h(
        "the colour guard's contrast in c/(1+c) units, in (0, 1)"))
    color_guard_source: str = field(default="color", metadata=_h(
        "the colour the guard's mask compares: color (the pixels' own) or prefiltered (its NL-means prefilter: "
        "a noisy bright neighbour is not taken for a highlight)", choices=("color", "prefiltered")))
    color_guard_floor: float = field(default=1.0, metadata=_h(
        "the value the colour guard raises the learned colour weight to (> 0; 1: the plain filter's lambda)"))
    noisy_blend: bool = field(default=False, metadata=_h(
        "one more learned per-pixel output: the filter's result is blended with the pixel's noisy colour, "
        "alpha = 1 - exp(-beta) of the filtered one (lbf.filter.blend; docs/filter.md, \"Noisy blend\")"))
    output_spike_ddof: int = field(default=0, metadata=_h("post-filter spike test's std: 1/(n - ddof), 0 or 1"))
    output_spike_min_neighbours: int = field(default=5, metadata=_h(
        "post-filter spike test: pixels with fewer in-image neighbours are not tested (3: every pixel)"))
    output_spike_space: str = field(default="demodulated", metadata=_h(
        "what the post-filter spike removal (validation and the exported model's inference) tests: the output, "
        "or with --albedo-demodulation the output divided by the albedo factor, so texture finer than a pixel is "
        "not taken for fireflies (docs/filter.md)", choices=OUTPUT_SPIKE_SPACES))
    progress: bool = field(default=True, metadata=_h("show progress bars"))
    world_size: int = field(default=0, metadata=_h(
        "training processes; set by torchrun (0: take it from the environment, 1 without torchrun); "
        "recorded in config.json, may change on resumption"))

    def feature_config(self):
        """The lbf.features.config.FeatureConfig of this run (its preprocessing)."""
        from lbf.features.config import FeatureConfig

        return FeatureConfig(color_spike_test=self.color_spike_test, spike_ddof=self.spike_ddof, mad=self.mad,
                             prefilter_count_outside=self.prefilter_count_outside,
                             color_features=self.color_features, context_radius=self.context_radius)

    def validate(self, scene_count: int | None = None) -> None:
        """Raise UsageError naming the first flag whose value cannot be trained with.

        ``scene_count`` (the dataset's number of scenes), when given, bounds ``--val-scenes``.
        """
        checks = [
            (self.epochs >= 1, f"--epochs {self.epochs}: must be at least 1"),
            (self.steps_per_epoch >= 1, f"--steps-per-epoch {self.steps_per_epoch}: must be at least 1"),
            (self.images_per_batch >= 1, f"--images-per-batch {self.images_per_batch}: must be at least 1"),
            (self.batch_pixels >= self.images_per_batch,
             f"--batch-pixels {self.batch_pixels}: below --images-per-batch {self.images_per_batch} "
             f"(each image of a batch needs at least one pixel)"),
            (len(self.spp) >= 1 and all(s >= 1 for s in self.spp), f"--spp {list(self.spp)}: need levels >= 1"),
            (len(set(self.spp)) == len(self.spp), f"--spp {list(self.spp)}: a level is repeated"),
            (self.val_scenes >= 0, f"--val-scenes {self.val_scenes}: must be >= 0"),
            (self.lr > 0 and self.lr < float("inf"), f"--lr {self.lr}: must be a positive number"),
            (0 < self.lr_min_factor <= 1, f"--lr-min-factor {self.lr_min_factor}: must be in (0, 1]"),
            (len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), f"--hidden {list(self.hidden)}: sizes >= 1"),
            (self.radius >= 1, f"--radius {self.radius}: must be at least 1"),
            (0 <= self.context_radius <= MAX_CONTEXT_RADIUS,
             f"--context-radius {self.context_radius}: must be in 0..{MAX_CONTEXT_RADIUS}"),
            (self.color_distance in ("auto", "linear") or self.variant != "nlm",
             f"--color-distance {self.color_distance}: the nlm variant's patch distance is linear only; "
             f"use linear or auto with --variant nlm"),
            (self.loss_epsilon > 0, f"--loss-epsilon {self.loss_epsilon}: must be > 0"),
            (0 <= self.color_weight_floor < float("inf"),
             f"--color-weight-floor {self.color_weight_floor}: must be a number >= 0"),
            (self.color_guard_radius >= 0, f"--color-guard-radius {self.color_guard_radius}: must be >= 0"),
            (0 < self.color_guard_threshold < 1,
             f"--color-guard-threshold {self.color_guard_threshold}: must be in (0, 1)"),
            (0 < self.color_guard_floor < float("inf"), f"--color-guard-floor {self.color_guard_floor}: must be > 0"),
            (self.threads >= 0, f"--threads {self.threads}: must be >= 0"),
            (self.ref_noise_target > 0 and self.ref_noise_target < float("inf"),
             f"--ref-noise-target {self.ref_noise_target}: must be a positive number"),
            (self.val_max_images >= 0, f"--val-max-images {self.val_max_images}: must be >= 0"),
            (self.grad_clip >= 0 and self.grad_clip < float("inf"),
             f"--grad-clip {self.grad_clip}: must be >= 0 (0: no clipping)"),
            (self.world_size >= 0, f"--world-size {self.world_size}: must be >= 0 (0: from the environment)"),
        ]
        if scene_count is not None:
            checks.append((self.val_scenes < scene_count,
                           f"--val-scenes {self.val_scenes}: the dataset {self.data} has {scene_count} scene(s); "
                           f"at most {max(scene_count - 1, 0)} can be held out (one must stay for training)"))
        for ok, message in checks:
            if not ok:
                raise UsageError(message)


def resolved_color_distance(cfg: "TrainConfig") -> str:
    """The FilterConfig.color_distance of a run: --color-distance, with auto resolved by the variant, and the
    compressed distance made the prefiltered guide's with --color-guide."""
    distance = cfg.color_distance
    if distance == "auto":
        distance = "linear" if cfg.variant == "nlm" else "compressed"
    if distance == "compressed" and cfg.color_guide:
        distance = "compressed_prefiltered"
    return distance


def with_preset(cfg: TrainConfig, name: str) -> TrainConfig:
    """``cfg`` with preset ``name`` and every field the preset sets (lbf.presets) at the preset's value."""
    import dataclasses

    from lbf import presets

    try:
        fields = {**presets.feature_fields(name), **presets.filter_fields(name)}
    except ValueError as exc:
        raise UsageError(f"--preset {name!r}: {exc}") from None
    if name == "paper":
        fields.update(presets.PAPER_NETWORK)
    if name == "ours":  # the defaults of every preset field
        base = TrainConfig()
        fields = {k: getattr(base, k) for k in (*presets.PAPER_FEATURES, *presets.PAPER_FILTER, *presets.PAPER_NETWORK)}
    return dataclasses.replace(cfg, preset=name, **fields)
