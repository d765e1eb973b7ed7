"""Training data: (scene, spp) images with their precomputed filter inputs, cached on disk.

Features are computed once per buffer file and cached under a key made of the
file's identity (path, size, mtime) and the feature code version, so editing
a dataset or the feature code invalidates the cache by itself.
"""
from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbf import __version__
from lbf.buffers import BufferError
from lbf.dataset import Manifest, SceneEntry
from lbf.filter_inputs import FilterInputs
from lbf.errors import DiskFullError, UsageError, is_disk_full
from lbf.fsutil import atomic_path

CACHE_FORMAT = 2  # 2: the reference's variance is cached too


@dataclass
class TrainingImage:
    """One noisy image with its filter inputs and the reference colour (H, W, 3) float32."""

    scene_id: str
    family: str
    spp: int
    inputs: FilterInputs
    reference: np.ndarray
    #: Variance of the reference's mean (H, W, 3) float32 (every lbf reference file stores it).
    reference_var: np.ndarray | None = None
    #: Which dataset the image came from: "" for --data, else the resolved folder of an --extra-data set
    #: (images of one scene and spp from two datasets differ by it).
    source: str = ""


class DataProblem(Exception):
    """A training item that cannot be used; the message names it."""


def _file_identity(path: Path) -> dict:
    st = path.stat()
    return {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _feature_code_digest(config=None) -> str:
    """Digest of the feature extraction source and of a non-default FeatureConfig (lbf.features.config), so a
    code change or another preprocessing invalidates cached features."""
    import dataclasses

    import lbf.features as feats
    from lbf.features.config import FeatureConfig

    h = hashlib.sha256(__version__.encode())
    for p in sorted(Path(feats.__file__).parent.glob("*.py")):
        h.update(p.read_bytes())
    if config is not None and config != FeatureConfig():
        h.update(json.dumps(dataclasses.asdict(config), sort_keys=True).encode())
    return h.hexdigest()[:16]


def cache_key(buffer_path: Path, reference_path: Path, code_digest: str) -> str:
    ident = {"format": CACHE_FORMAT, "buffers": _file_identity(buffer_path),
             "reference": _file_identity(reference_path), "features": code_digest}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:24]


def _compute(scene: SceneEntry, spp: int, config=None) -> tuple[FilterInputs, np.ndarray, np.ndarray]:
    from lbf import exr
    from lbf.features import prepare_inputs

    buffers = exr.read_buffers(scene.buffer_path(spp))
    if buffers.spp != spp:
        raise DataProblem(f"{scene.buffer_path(spp)}: header says spp {buffers.spp}, manifest says {spp}")
    ref = exr.read_reference(scene.reference_path)
    if ref.mean.shape != buffers.color.shape:
        raise DataProblem(f"{scene.reference_path}: reference is {ref.mean.shape[:2]}, buffers are "
                          f"{buffers.color.shape[:2]}")
    return prepare_inputs(buffers, config), ref.mean, ref.var


def load_image(scene: SceneEntry, spp: int, cache_dir: Path, code_digest: str, config=None) -> TrainingImage:
    """Filter inputs of (scene, spp), from the cache or computed and cached. Raises DataProblem.

    ``config``: the lbf.features.config.FeatureConfig (None: defaults); ``code_digest`` must be
    _feature_code_digest(config)."""
    bpath, rpath = scene.buffer_path(spp), scene.reference_path
    for p in (bpath, rpath):
        if not p.exists():
            raise DataProblem(f"scene {scene.id} spp {spp}: missing {p}")
    key = cache_key(bpath, rpath, code_digest)
    cpath = cache_dir / f"{scene.id}_spp{spp:04d}_{key}.npz"
    if cpath.exists():
        try:
            with np.load(cpath) as z:
                inputs = FilterInputs(z["color"], z["color_var"], z["features"], z["feature_var"], z["secondary"],
                                      int(z["spp"]), z["screen_offset"] if "screen_offset" in z.files else None)
                return TrainingImage(scene.id, scene.family, spp, inputs, z["reference"], z["reference_var"])
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError):
            cpath.unlink(missing_ok=True)  # a corrupt cache entry is recomputed
    try:
        inputs, reference, reference_var = _compute(scene, spp, config)
    except BufferError as exc:
        raise DataProblem(str(exc)) from None
    for name in ("color", "color_var", "features", "feature_var", "secondary"):
        arr = getattr(inputs, name)
        if not np.isfinite(arr).all():
            raise DataProblem(f"scene {scene.id} spp {spp}: feature extraction produced NaN/Inf in {name}")
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(cpath, suffix=".npz") as tmp:
            with open(tmp, "wb") as f:
                extra = {} if inputs.screen_offset is None else {"screen_offset": inputs.screen_offset}
                np.savez(f, color=inputs.color, color_var=inputs.color_var, features=inputs.features,
                         feature_var=inputs.feature_var, secondary=inputs.secondary, spp=inputs.spp,
                         reference=reference, reference_var=reference_var, **extra)
    except OSError as exc:
        if is_disk_full(exc):
            raise DiskFullError(cpath) from exc
        raise
    return TrainingImage(scene.id, scene.family, spp, inputs, reference, reference_var)


REF_NOISE_MODES = ("none", "mask", "soft")


def reference_weights(reference: np.ndarray, reference_var: np.ndarray | None, mode: str, target: float,
                      eps: float) -> np.ndarray | None:
    """Per-pixel training weights (H, W) float32 from how converged the reference is; None for ``mode`` 'none'.

    The error is lbf.stats.relative_std_error(reference, reference_var, eps). ``mask``: 1 where
    it is <= ``target``, else 0; ``soft``: 1 / (1 + (error / target)^2). A missing variance
    (None) counts as a converged reference (weights 1).
    """
    from lbf.stats import relative_std_error

    if mode not in REF_NOISE_MODES:
        raise UsageError(f"--ref-noise-weight {mode!r}: expected one of {', '.join(REF_NOISE_MODES)}")
    if mode == "none":
        return None
    if reference_var is None:
        return np.ones(reference.shape[:2], np.float32)
    err = relative_std_error(reference, reference_var, eps).astype(np.float64)
    if mode == "mask":
        return (err <= target).astype(np.float32)
    return (1.0 / (1.0 + (err / target) ** 2)).astype(np.float32)


def load_images(manifest: Manifest, scene_ids: list[str], spp_levels: tuple[int, ...], cache_dir: Path,
                progress: bool = True, config=None) -> tuple[list[TrainingImage], list[str]]:
    """Load every (scene, spp) item; returns (images, problems) where each problem names a skipped item.
    ``config``: the lbf.features.config.FeatureConfig of the preprocessing (None: defaults)."""
    from tqdm import tqdm

    digest = _feature_code_digest(config)
    items = [(manifest.scene(s), spp) for s in scene_ids for spp in spp_levels]
    images, problems = [], []
    for scene, spp in tqdm(items, desc="features", unit="img", disable=not progress, leave=False):
        if spp not in scene.spp and not scene.buffer_path(spp).exists():
            problems.append(f"scene {scene.id}: spp {spp} not rendered")
            continue
        try:
            images.append(load_image(scene, spp, cache_dir, digest, config))
        except DataProblem as exc:
            problems.append(str(exc))
    return images, problems


def extra_images(primary: Manifest, extra: Manifest, scene_ids: list[str], spp_levels: tuple[int, ...],
                 cache_dir: Path, progress: bool = True, config=None) -> tuple[list[TrainingImage], list[str]]:
    """The images of ``scene_ids`` in another dataset of the same scenes (``lbf train --extra-data``), at the
    levels of ``spp_levels`` it was made with; each image's ``source`` is that folder (resolved).

    A scene id of both datasets must have the same family and seed (UsageError otherwise); scenes the
    extra dataset lacks are skipped and named in the problems.
    """
    mine = {s.id: s for s in primary.scenes}
    theirs = {s.id: s for s in extra.scenes}
    for sid in scene_ids:
        a, b = mine.get(sid), theirs.get(sid)
        if a is not None and b is not None and (a.family, a.seed) != (b.family, b.seed):
            raise UsageError(f"--extra-data {extra.root}: scene {sid} is {b.family} seed {b.seed} there but "
                             f"{a.family} seed {a.seed} in {primary.root}; not the same scenes")
    made = extra.config.get("spp")
    levels = tuple(s for s in spp_levels if made is None or s in made)
    present = [sid for sid in scene_ids if sid in theirs]
    problems = [f"--extra-data {extra.root}: no scene {sid}" for sid in scene_ids if sid not in theirs]
    images, more = load_images(extra, present, levels, cache_dir, progress, config)
    tag = str(Path(extra.root).resolve())
    for im in images:
        im.source = tag
    return images, problems + more


def split_scenes(scene_ids: list[str], val_count: int, seed: int) -> tuple[list[str], list[str]]:
    """Seeded split of scene ids into (train, validation); UsageError unless a training scene stays."""
    ids = sorted(scene_ids)
    if not 0 <= val_count < len(ids):
        raise UsageError(f"--val-scenes {val_count}: the dataset has {len(ids)} scene(s); at most "
                         f"{max(len(ids) - 1, 0)} can be held out (one must stay for training)")
    order = np.random.default_rng(seed).permutation(len(ids))
    val = sorted(ids[i] for i in order[:val_count])
    return [i for i in ids if i not in val], val


def fit_standardisation(images: list[TrainingImage], max_pixels: int = 400_000,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std (F,) float32 of the secondary features over the training images (F = 36, or 42
    with the colour features).

    spp levels contribute equally because every image contributes the same number of pixels.
    """
    rng = np.random.default_rng(seed)
    per_image = max(1, max_pixels // max(len(images), 1))
    rows = []
    for img in images:
        flat = img.inputs.secondary.reshape(-1, img.inputs.secondary.shape[-1])
        rows.append(flat[rng.integers(0, flat.shape[0], per_image)])
    stack = np.concatenate(rows).astype(np.float64)
    return stack.mean(0).astype(np.float32), stack.std(0).astype(np.float32)


def cache_dir_for(data: str, cache: str) -> Path:
    return Path(cache) if cache else Path(data) / ".lbf_cache"


__all__ = ["TrainingImage", "DataProblem", "load_images", "extra_images", "reference_weights", "split_scenes", "fit_standardisation", "cache_dir_for"]
