"""The Python API for scripts: render, denoise, read and write, without the command line.

Reached as attributes of the package (``lbf.render``, ``lbf.denoise``, ...; see lbf/__init__.py),
each imported on first use, so ``import lbf`` stays cheap. Images are float32 (H, W, 3) numpy
arrays, linear HDR radiance; errors a caller can cause are lbf.errors.LbfError subclasses.
docs/api.md describes every function with an example.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lbf.errors import UsageError, require

if TYPE_CHECKING:  # pragma: no cover
    from lbf.buffers import PixelBuffers, Reference


def _scene(scene_path: str | os.PathLike, spp: int, seed: int, res: tuple[int, int] | None,
           max_depth: int | None):
    """(mi.Scene, max_depth) of a Mitsuba 3 XML file, rewritten as ``lbf render`` does (box filter, lbf_features)."""
    require("mitsuba", "lbf.render")
    from lbf.datagen.mitsuba_setup import init_mitsuba

    init_mitsuba()
    import lbf.datagen.integrator  # noqa: F401  (registers lbf_features before the scene loads)
    from lbf.datagen.render_cli import RenderConfig, load_scene, validate_config

    cfg = validate_config(RenderConfig(spp=spp, out="(memory)", res=tuple(res) if res else None, seed=seed,
                                       max_depth=max_depth))
    return load_scene(Path(scene_path), cfg)


def render(scene_path: str | os.PathLike, spp: int = 8, seed: int = 0, *, res: tuple[int, int] | None = None,
           max_depth: int | None = None, samples: bool = False) -> "PixelBuffers":
    """Render noisy buffers of a Mitsuba 3 XML scene, as ``lbf render`` does, without writing a file.

    ``spp`` even and >= 2; ``res`` (W, H) overrides the film's resolution; ``max_depth`` defaults to
    the scene integrator's (else 8); ``samples`` also records per-sample data (needed by ``rpf``).
    Needs the 'render' extra (Mitsuba): MissingExtraError otherwise.
    """
    from lbf.datagen.renderer import render_buffers

    scene, depth = _scene(scene_path, spp, seed, res, max_depth)
    buffers = render_buffers(scene, spp, seed, max_depth=depth, record_samples=samples)
    buffers.attributes.update(scene_id=Path(scene_path).stem, scene_file=str(Path(scene_path).resolve()))
    return buffers


def render_reference(scene_path: str | os.PathLike, spp: int = 1024, seed: int = 1, *,
                     res: tuple[int, int] | None = None, max_depth: int | None = None,
                     pass_spp: int = 128) -> "Reference":
    """Render a high-spp reference (colour mean and variance of the mean) of a Mitsuba 3 XML scene.

    Use another ``seed`` than the noisy render's (``lbf render`` uses seed + 1). Needs the 'render' extra.
    """
    from lbf.datagen.renderer import render_reference as _render_reference

    if spp < 1 or pass_spp < 1:
        raise UsageError(f"render_reference: spp {spp} and pass_spp {pass_spp} must be >= 1")
    scene, depth = _scene(scene_path, 2, seed, res, max_depth)
    ref = _render_reference(scene, spp, seed, max_depth=depth, pass_spp=pass_spp, progress=False)
    ref.attributes.update(scene_id=Path(scene_path).stem, scene_file=str(Path(scene_path).resolve()))
    return ref


def denoise(buffers: "PixelBuffers | str | os.PathLike", method: str = "lbf-select", **options: Any) -> np.ndarray:
    """Denoise ``buffers`` (PixelBuffers, or the path of a buffer file) with ``method``.

    ``method`` is any name of ``lbf denoise --method`` (lbf-select, the default, lbf, cbf, oidn, nlm, sure, lwr,
    rpf, ...); ``options`` are that method's keyword options (e.g. ``model="model.onnx"`` for lbf and lbf-select,
    ``k=0.6`` for nlm).
    Returns the denoised colour, (H, W, 3) float32.
    """
    from lbf.buffers import PixelBuffers
    from lbf.methods import METHODS, create_method

    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    try:
        denoiser = create_method(method, **options)
    except TypeError as exc:  # an unknown option name
        raise UsageError(f"method {method!r}: {exc}") from None
    if isinstance(buffers, (str, os.PathLike)):
        from lbf.exr import read_buffers as _read

        buffers = _read(buffers, load_samples=bool(getattr(denoiser, "needs_samples", False)))
    if not isinstance(buffers, PixelBuffers):
        raise UsageError(f"denoise: expected PixelBuffers or a buffer file path, got {type(buffers).__name__}")
    image = np.asarray(denoiser.denoise(buffers), dtype=np.float32)
    if image.shape != (buffers.height, buffers.width, 3):
        raise RuntimeError(f"method {method!r} returned shape {image.shape}, expected "
                           f"{(buffers.height, buffers.width, 3)}")  # a bug of the method, not the caller's
    return image


def read_buffers(path: str | os.PathLike, samples: bool = False) -> "PixelBuffers":
    """Read a buffer file written by ``lbf render``/``lbf datagen`` (``samples``: also its per-sample sidecar)."""
    from lbf.exr import read_buffers as _read

    return _read(path, load_samples=samples)


def write_buffers(path: str | os.PathLike, buffers: "PixelBuffers") -> None:
    """Write ``buffers`` as a buffer file (.exr; per-sample records, if any, go to its sidecar)."""
    from lbf.exr import write_buffers as _write

    _write(path, buffers)


def read_reference(path: str | os.PathLike) -> "Reference":
    """Read a reference file (colour mean and variance, (H, W, 3) float32 each)."""
    from lbf.exr import read_reference as _read

    return _read(path)


def write_reference(path: str | os.PathLike, reference: "Reference") -> None:
    """Write a reference file (.exr)."""
    from lbf.exr import write_reference as _write

    _write(path, reference)


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an (H, W, 3) float32 colour image as an RGB .exr (what ``lbf denoise`` writes)."""
    from lbf.exr import write_rgb

    write_rgb(path, np.asarray(image, dtype=np.float32))


__all__ = ["render", "render_reference", "denoise", "read_buffers", "write_buffers", "read_reference",
           "write_reference", "write_image"]
