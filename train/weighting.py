"""Per-image loss weights (``lbf train --image-weight``): every (scene, spp) image counts by its relative error.

The relMSE of a batch is dominated by the few images whose error is large (caustics, noisy references,
4 spp), while the quality target is a geometric mean over scenes, to which every scene contributes by its
*ratio* of errors. ``baseline`` divides each image's loss by that image's error under a fixed filter (the
LBF paper's typical θ everywhere), so each image's gradient is that of log(relMSE) to first order, and
multiplies by the geometric mean of those baselines, so the loss keeps its usual scale (and
``--grad-clip`` its meaning).
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from lbf.errors import LbfError
from lbf.fsutil import atomic_path

IMAGE_WEIGHT_MODES = ("none", "baseline")
#: Every STRIDE-th row and column (from STRIDE // 2) is filtered for an image's baseline error.
STRIDE = 3
BASELINE_FORMAT = 1


def _fixed_theta(num: int) -> np.ndarray:
    from lbf import channels as ch
    from lbf.filter.config import TYPICAL_THETA
    from lbf.model import INITIAL_THETA_FLOOR

    names = ch.THETA_NAMES
    th = [max(TYPICAL_THETA[n], INITIAL_THETA_FLOOR) for n in names]
    return np.asarray(th[:num], np.float32)


def baseline_error(image, radius: int, eps: float) -> float:
    """relMSE (ε = ``eps``) of the bilateral filter with the typical θ at every pixel of ``image`` (a
    lbf.train.data.TrainingImage), on the stride-3 pixel grid; > 0."""
    import torch

    from lbf.filter.config import FilterConfig
    from lbf.filter.torch_filter import filter_pixels, image_tensors

    h, w = image.inputs.height, image.inputs.width
    yy, xx = np.meshgrid(np.arange(STRIDE // 2, h, STRIDE), np.arange(STRIDE // 2, w, STRIDE), indexing="ij")
    ys, xs = torch.from_numpy(yy.reshape(-1)), torch.from_numpy(xx.reshape(-1))
    cfg = FilterConfig(radius=radius)
    theta = torch.from_numpy(np.tile(_fixed_theta(cfg.num_theta), (ys.shape[0], 1)))
    with torch.no_grad():
        out = filter_pixels(image_tensors(image.inputs, torch.float32), ys, xs, theta, cfg).numpy()
    ref = image.reference[yy, xx].reshape(-1, 3)
    err = float(np.mean((out.astype(np.float64) - ref) ** 2 / (ref.astype(np.float64) ** 2 + eps)))
    return max(err, 1e-12)


def image_weights(images: list, mode: str, radius: int, eps: float, cache_dir: Path | None = None,
                  feature_config=None) -> list[float]:
    """One loss weight per image (mode 'none': all 1; 'baseline': G / b_i, b_i = baseline_error, G their
    geometric mean). The baselines are cached in ``cache_dir`` (JSON keyed by scene, spp, source dataset of an
    --extra-data image, radius, ε and the feature-cache digest of ``feature_config``, the images' preprocessing),
    so a rerun does not filter the images again."""
    if mode == "none" or not images:
        return [1.0] * len(images)
    if mode not in IMAGE_WEIGHT_MODES:
        raise ValueError(f"image weight mode must be one of {IMAGE_WEIGHT_MODES}, got {mode!r}")
    from lbf.train.data import _feature_code_digest

    tag = hashlib.sha256(json.dumps([BASELINE_FORMAT, radius, eps, _feature_code_digest(feature_config)]).encode()).hexdigest()[:12]
    path = None if cache_dir is None else Path(cache_dir) / f"image_baselines_{tag}.json"
    known: dict[str, float] = {}
    if path is not None and path.exists():
        try:
            known = {str(k): float(v) for k, v in json.loads(path.read_text()).items()}
        except (OSError, ValueError, AttributeError):
            known = {}
    base = []
    for im in images:
        key = f"{im.scene_id}@{im.spp}" + (f"@{im.source}" if getattr(im, "source", "") else "")
        if key not in known:
            known[key] = baseline_error(im, radius, eps)
        base.append(known[key])
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path, suffix=".json") as tmp:
                Path(tmp).write_text(json.dumps(known, sort_keys=True))
        except (OSError, LbfError):
            pass  # the cache is an optimisation only
    g = math.exp(float(np.mean(np.log(base))))
    return [g / b for b in base]
