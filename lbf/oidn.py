"""Intel Open Image Denoise (pyoidn) behind the method interface: the production reference point.

OIDN's RT filter gets the noisy colour mean, the first-hit albedo (texture 1
mean) and the shading normal mean as auxiliary images, in HDR mode. The
auxiliary buffers are noisy too (they are pixel means of a few samples), so
``clean_aux`` stays False and OIDN prefilters them itself.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers

QUALITIES = ("high", "balanced", "fast", "default")
#: Images smaller than this (either side) are mirror-padded to it and cropped back: OIDN's network
#: needs some context (a 1x1 input came back ~15x too dark).
MIN_SIZE = 16


def _pad_widths(h: int, w: int) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    py, px = max(0, MIN_SIZE - h), max(0, MIN_SIZE - w)
    return (py // 2, py - py // 2), (px // 2, px - px // 2), (0, 0)


def _pad(image: np.ndarray | None, widths) -> np.ndarray | None:
    """Mirror-pad (H, W, C) ``image`` (edge pixels repeated, works for 1-pixel images)."""
    if image is None:
        return None
    return np.ascontiguousarray(np.pad(image, widths, mode="symmetric"), dtype=np.float32)


def import_pyoidn() -> Any:
    """``import pyoidn`` without letting it import torch (unless torch is loaded already).

    pyoidn tries ``import torch`` at import time only to accept torch tensors, which lbf never
    passes; that import costs seconds and `lbf denoise` never loads torch. So while pyoidn is
    first imported, ``torch`` is marked unavailable in ``sys.modules`` (pyoidn then works on NumPy
    arrays only, in this process) and the mark is removed right after.
    """
    if "pyoidn" in sys.modules or "torch" in sys.modules:
        import pyoidn

        return pyoidn
    sys.modules["torch"] = None  # type: ignore[assignment]  # `import torch` raises ImportError meanwhile
    try:
        import pyoidn
    finally:
        if sys.modules.get("torch", 0) is None:
            del sys.modules["torch"]
    return pyoidn


@dataclass(frozen=True)
class OIDNParams:
    """Options of the OIDN method (defaults: OIDN's final-frame settings)."""

    quality: str = "high"
    use_albedo: bool = True
    use_normal: bool = True
    hdr: bool = True

    def __post_init__(self) -> None:
        if self.quality not in QUALITIES:
            raise ValueError(f"oidn quality {self.quality!r}; expected one of {', '.join(QUALITIES)}")


class OIDNDenoiser:
    """OIDN RT filter: ``denoise(buffers) -> (H, W, 3) float32`` linear HDR, >= 0."""

    name = "oidn"
    needs_samples = False
    #: colour, albedo (texture 1) and normal means: all OIDN is given
    reads = tuple(ch.stat_key(f, ch.MEAN) for f in (ch.COLOR, ch.TEXTURE1, ch.NORMAL))

    def __init__(self, **options: object) -> None:
        self.params = replace(OIDNParams(), **options)  # TypeError names an unknown option
        self._pyoidn = import_pyoidn()  # imported here: a missing wheel is a failure of this method only

    def denoise(self, buffers: PixelBuffers) -> np.ndarray:
        color = np.ascontiguousarray(np.maximum(buffers.color, 0.0), dtype=np.float32)
        # OIDN documents albedo in [0, 1] and normals in [-1, 1].
        albedo = (np.ascontiguousarray(np.clip(buffers[ch.TEXTURE1].mean, 0.0, 1.0), dtype=np.float32)
                  if self.params.use_albedo else None)
        normal = None
        if self.params.use_normal:
            if albedo is None:
                raise ValueError("oidn: a normal image needs an albedo image too (OIDN's rule)")
            normal = np.ascontiguousarray(np.clip(buffers[ch.NORMAL].mean, -1.0, 1.0), dtype=np.float32)
        h, w = color.shape[:2]
        widths = _pad_widths(h, w)
        if any(a or b for a, b in widths):
            color, albedo, normal = (_pad(x, widths) for x in (color, albedo, normal))
        out = self._pyoidn.denoise(color, albedo, normal, hdr=self.params.hdr, quality=self.params.quality)
        out = np.asarray(out, dtype=np.float32)[widths[0][0]:widths[0][0] + h, widths[1][0]:widths[1][0] + w]
        return np.ascontiguousarray(np.maximum(out, 0.0))
