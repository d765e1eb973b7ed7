"""Synthetic buffers without a renderer, for tests and benchmarks.

A toy scene: two planes at different depths split by a vertical edge, a
checkerboard texture on the left, a soft shadow band, and colour = texture *
shading. Per-sample noise is drawn and reduced to statistics exactly as the
renderer does, so half buffers and variances are consistent.
"""
from __future__ import annotations

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers, Reference, buffers_from_arrays
from lbf.stats import stats_from_samples


def clean_scene(height: int, width: int, checker: int = 8) -> dict[str, np.ndarray]:
    """Noise-free per-pixel features of the toy scene, each (H, W, C) float32."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    left = x < width / 2
    world = np.stack([x / width, y / height, np.where(left, 1.0, 2.0)], -1)
    normal = np.where(left[..., None], [0.0, 0.0, 1.0], [0.0, 0.7071, 0.7071]).astype(np.float32)
    check = (((x // checker) + (y // checker)) % 2).astype(np.float32)
    tex1 = np.where(left[..., None], np.stack([0.2 + 0.6 * check, 0.3 + 0.2 * check, 0.5 * np.ones_like(check)], -1),
                    np.array([0.7, 0.5, 0.3], np.float32))
    tex2 = np.full((height, width, 3), 0.5, np.float32)
    shadow = 1.0 - 0.8 * np.exp(-(((y - height * 0.6) / (height * 0.08)) ** 2))
    vis = shadow[..., None]
    color = tex1 * (0.2 + 0.8 * vis)
    screen = np.stack([x + 0.5, y + 0.5], -1)
    return {ch.SCREEN: screen, ch.COLOR: color, ch.WORLD: world, ch.NORMAL: normal,
            ch.TEXTURE1: tex1, ch.TEXTURE2: tex2, ch.VISIBILITY: vis.astype(np.float32)}


def synthetic_buffers(height: int = 32, width: int = 32, spp: int = 8, noise: float = 0.5,
                      seed: int = 0, with_samples: bool = False) -> tuple[PixelBuffers, Reference]:
    """Noisy buffers and their reference for the toy scene.

    Colour samples are the clean colour times (1 + noise * N(0,1)) clipped at 0,
    visibility samples are Bernoulli with the clean visibility as probability,
    geometry features get small jitter. Returns (PixelBuffers, Reference).
    """
    rng = np.random.default_rng(seed)
    clean = clean_scene(height, width)
    h, w, s = height, width, spp
    samples = {}
    jitter = rng.random((h, w, s, 2), dtype=np.float32)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    samples[ch.SCREEN] = np.stack([x[..., None] + jitter[..., 0], y[..., None] + jitter[..., 1]], -1)
    vis = (rng.random((h, w, s, 1)) < clean[ch.VISIBILITY][:, :, None]).astype(np.float32)
    shade = 0.2 + 0.8 * vis
    col = clean[ch.TEXTURE1][:, :, None] * shade * (1 + noise * rng.standard_normal((h, w, s, 3)))
    samples[ch.COLOR] = np.maximum(col, 0).astype(np.float32)
    samples[ch.VISIBILITY] = vis
    for f in (ch.WORLD, ch.NORMAL, ch.TEXTURE1, ch.TEXTURE2):
        samples[f] = (clean[f][:, :, None] + 0.01 * rng.standard_normal((h, w, s, clean[f].shape[-1]))).astype(np.float32)
    arrays = {}
    for f in ch.PRIMARY_FEATURES:
        for stat, arr in stats_from_samples(samples[f]).items():
            arrays[f"{f}.{stat}"] = arr
    records = None
    if with_samples:
        rand = rng.random((h, w, s, len(ch.SAMPLE_RANDOM_CHANNELS)), dtype=np.float32)
        parts = [samples[f] for f in ch.PRIMARY_FEATURES] + [rand]
        records = np.concatenate(parts, axis=-1)
    bufs = buffers_from_arrays(arrays, spp, {"scene_id": f"synthetic-{seed}", "seed": seed, "renderer": "synthetic"},
                               records)
    ref_color = (clean[ch.TEXTURE1] * (0.2 + 0.8 * clean[ch.VISIBILITY])).astype(np.float32)
    ref = Reference(ref_color, np.zeros_like(ref_color), 1 << 20, {"scene_id": f"synthetic-{seed}"})
    return bufs, ref


def write_synthetic_dataset(root, scenes: int = 3, size: int = 24, spp_levels: tuple[int, ...] = (4, 8),
                            seed: int = 0, with_samples: bool = False):
    """Write a dataset folder (lbf.dataset layout) of synthetic scenes; returns its Manifest."""
    from pathlib import Path

    from lbf import exr
    from lbf.dataset import Manifest, SceneEntry, save_manifest

    root = Path(root)
    entries = []
    for i in range(scenes):
        entry = SceneEntry(id=f"{i:04d}_synthetic", family="synthetic", seed=seed + i, root=root)
        for spp in spp_levels:
            bufs, ref = synthetic_buffers(size, size, spp, noise=0.5, seed=seed * 1000 + i * 17 + spp,
                                          with_samples=with_samples)
            exr.write_buffers(entry.buffer_path(spp), bufs)
            entry.spp.append(spp)
        exr.write_reference(entry.reference_path, ref)
        entry.ref_spp = ref.spp
        entries.append(entry)
    manifest = Manifest(root, entries, config={"generator": "lbf.synthetic"}, versions={"renderer": "synthetic"})
    save_manifest(manifest)
    return manifest
