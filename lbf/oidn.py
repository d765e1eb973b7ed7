"""Intel Open Image Denoise (pyoidn) behind the method interface: the production reference point.

OIDN's RT filter gets the noisy colour mean, the first-hit albedo (texture 1
mean) and the shading normal mean as auxiliary images, in HDR mode. The
auxiliary buffers are noisy too (they are pixel means of a few samples), so
``clean_aux`` stays False and OIDN prefilters them itself.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers

QUALITIES = ("high", "balanced", "fast", "default")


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

    def __init__(self, **options: object) -> None:
        self.params = replace(OIDNParams(), **options)  # TypeError names an unknown option
        import pyoidn  # imported here: a missing wheel is a failure of this method only

        self._pyoidn = pyoidn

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
        out = self._pyoidn.denoise(color, albedo, normal, hdr=self.params.hdr, quality=self.params.quality)
        return np.maximum(np.asarray(out, dtype=np.float32), 0.0)
