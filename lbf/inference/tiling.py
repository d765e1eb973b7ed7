"""Tiled processing with a halo: bounded memory on large images, the same result as one untiled call.

A per-tile function ``fn(PixelBuffers) -> (h, w, 3)`` is run on each tile grown
by ``halo`` pixels on every side (clamped at the image border) and only the
tile's core is kept. When every output pixel depends only on inputs within
``halo`` pixels (windows clamped at the image border), the stitched result is
the untiled result. Padded tile origins are multiples of ``align`` so that
anything aligned to a block grid anchored at (0, 0) sees the same grid.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Iterator

import numpy as np

from lbf import channels as ch
from lbf.buffers import FeatureStats, PixelBuffers, mean_spp

#: Default tile core size of the tiled LBF / CBF pipeline (pixels, a multiple of 64, the pipeline's alignment).
#: With the pipeline's 64-px halo a padded tile is 896 x 896 (0.8 MP, under 1 GB of working memory): at
#: 3840x2160 the halos add 27 % to the pixels processed, against 53 % with 512-px tiles (docs/benchmarks.md,
#: "Tile size and malloc").
DEFAULT_TILE = 768


@dataclass(frozen=True)
class Tile:
    """Core [y0:y1, x0:x1] and padded [py0:py1, px0:px1] rectangles, in image pixels."""

    y0: int
    y1: int
    x0: int
    x1: int
    py0: int
    py1: int
    px0: int
    px1: int

    @property
    def core_in_padded(self) -> tuple[slice, slice]:
        """Slices of the core inside the padded tile's output."""
        return (slice(self.y0 - self.py0, self.y1 - self.py0), slice(self.x0 - self.px0, self.x1 - self.px0))


def round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple if multiple > 1 else value


def tile_grid(height: int, width: int, tile: int, halo: int, align: int = 1) -> list[Tile]:
    """Tiles covering an (height, width) image, row-major.

    ``tile`` (core size) is rounded up to a multiple of ``align`` and so is the
    halo, which keeps every padded origin a multiple of ``align`` (or 0).
    ``tile <= 0`` means one tile covering the image.
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"image size {height}x{width} is empty")
    if halo < 0:
        raise ValueError(f"halo {halo} is negative")
    if tile <= 0:
        return [Tile(0, height, 0, width, 0, height, 0, width)]
    tile = round_up(tile, align)
    halo = round_up(halo, align)
    out = []
    for y0 in range(0, height, tile):
        y1 = min(height, y0 + tile)
        for x0 in range(0, width, tile):
            x1 = min(width, x0 + tile)
            out.append(Tile(y0, y1, x0, x1, max(0, y0 - halo), min(height, y1 + halo),
                            max(0, x0 - halo), min(width, x1 + halo)))
    return out


def crop_view(buffers: PixelBuffers, y0: int, y1: int, x0: int, x1: int) -> PixelBuffers:
    """Like ``buffers.crop`` but every array is a view into ``buffers`` (no copy; not C-contiguous).

    For tile functions that copy what they use anyway: a tile then costs no second copy of its input.
    """
    feats = {k: FeatureStats(*(None if getattr(v, s) is None else getattr(v, s)[y0:y1, x0:x1] for s in ch.STATS))
             for k, v in buffers.features.items()}
    spp_map = None if buffers.spp_map is None else buffers.spp_map[y0:y1, x0:x1]
    return replace(buffers, features=feats, spp_map=spp_map, spp=buffers.spp if spp_map is None else mean_spp(spp_map),
                   samples=None if buffers.samples is None else buffers.samples.crop(y0, y1, x0, x1))


def run_tiled(buffers: PixelBuffers, fn: Callable[[PixelBuffers], np.ndarray], tile: int, halo: int,
              align: int = 1, progress: bool = False, desc: str = "tiles", views: bool = False) -> np.ndarray:
    """Apply ``fn`` tile by tile and stitch the cores: (H, W, 3) float32.

    One tile (tile <= 0, or an image no larger than one tile) calls ``fn(buffers)``
    directly. ``progress`` shows a tqdm bar over tiles on stderr. ``views``: hand ``fn``
    crops that are views (crop_view) instead of contiguous copies.
    """
    h, w = buffers.height, buffers.width
    grid = tile_grid(h, w, tile, halo, align)
    if len(grid) == 1:
        return _check_output(fn(buffers), (h, w))
    cut = crop_view if views else (lambda b, y0, y1, x0, x1: b.crop(y0, y1, x0, x1))
    return _stitch(grid, h, w, lambda t: cut(buffers, t.py0, t.py1, t.px0, t.px1), fn, progress, desc)


def run_tiled_bands(height: int, width: int, rows: Callable[[int, int], PixelBuffers],
                    fn: Callable[[PixelBuffers], np.ndarray], tile: int, halo: int, align: int = 1,
                    progress: bool = False, desc: str = "tiles") -> np.ndarray:
    """Like run_tiled, for an image that is never in memory whole: ``rows(y0, y1)`` gives rows [y0, y1).

    Tiles are visited row by row; the band of rows the current row of tiles needs (its halo
    included) is fetched once and dropped before the next, and ``fn`` gets views into it. Each tile
    sees the same numbers as a crop of the whole image, so the result equals run_tiled's.
    """
    grid = tile_grid(height, width, tile, halo, align)
    band: dict[tuple[int, int], PixelBuffers] = {}

    def tile_input(t: Tile) -> PixelBuffers:
        key = (t.py0, t.py1)
        if key not in band:
            band.clear()  # the previous band is released before the next is read
            band[key] = rows(t.py0, t.py1)
        b = band[key]
        if b.height != t.py1 - t.py0 or b.width != width:
            raise ValueError(f"rows({t.py0}, {t.py1}) gave {b.height}x{b.width}, expected {t.py1 - t.py0}x{width}")
        return crop_view(b, 0, t.py1 - t.py0, t.px0, t.px1)

    out = _stitch(grid, height, width, tile_input, fn, progress, desc)
    band.clear()
    return out


def _stitch(grid: list[Tile], h: int, w: int, tile_input: Callable[[Tile], PixelBuffers],
            fn: Callable[[PixelBuffers], np.ndarray], progress: bool, desc: str) -> np.ndarray:
    out = np.empty((h, w, 3), np.float32)
    for t in _progress(grid, progress, desc):
        crop = tile_input(t)
        res = _check_output(fn(crop), (t.py1 - t.py0, t.px1 - t.px0))
        out[t.y0:t.y1, t.x0:t.x1] = res[t.core_in_padded]
        del crop, res
    return out


def _check_output(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if image.shape != (*hw, 3):
        raise ValueError(f"tile function returned shape {image.shape}, expected {(*hw, 3)}")
    return np.asarray(image, np.float32)


def _progress(grid: list[Tile], enabled: bool, desc: str) -> Iterator[Tile]:
    if not enabled:
        return iter(grid)
    from tqdm import tqdm

    return iter(tqdm(grid, desc=desc, unit="tile", leave=False))
