"""Figures of the report: PNG encodings of images and heat maps, and the matplotlib plots.

Images are (H, W, 3) float32 linear HDR in, PNG bytes out (tonemapped with
lbf.metrics.tonemap, the same mapping PSNR and SSIM use).
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from lbf.evaluate.results import ResultRow
from lbf.metrics import RELMSE_EPSILON, tonemap

#: log10 range of the relMSE heat maps' colour scale, lower end (upper end: per scene, see heatmap_range).
HEATMAP_FLOOR = 1e-4


def png_bytes(rgb8: np.ndarray) -> bytes:
    """PNG encoding of an (H, W, 3) or (H, W, 4) uint8 image."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb8)).save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def image_png(image: np.ndarray) -> bytes:
    """Tonemapped PNG of an (H, W, 3) linear HDR image."""
    return png_bytes((tonemap(image) * 255.0 + 0.5).astype(np.uint8))


def heatmap_range(noisy_map: np.ndarray) -> tuple[float, float]:
    """Shared colour range (vmin, vmax) for one comparison: floor to the noisy input's 99th percentile."""
    hi = float(np.percentile(noisy_map, 99.0)) if noisy_map.size else 1.0
    return HEATMAP_FLOOR, max(hi, HEATMAP_FLOOR * 10.0)


def heatmap_png(err_map: np.ndarray, vmin: float, vmax: float) -> bytes:
    """PNG of an (H, W) relMSE map, log10 scale from vmin to vmax, 'inferno' colour map."""
    from matplotlib import colormaps

    lo, hi = math.log10(vmin), math.log10(vmax)
    t = (np.log10(np.maximum(err_map.astype(np.float64), vmin)) - lo) / max(hi - lo, 1e-12)
    rgba = colormaps["inferno"](np.clip(t, 0.0, 1.0))
    return png_bytes((rgba[..., :3] * 255.0 + 0.5).astype(np.uint8))


def zoom_window(err_map: np.ndarray, size: int) -> tuple[int, int, int, int]:
    """(x, y, w, h) of the size x size window with the highest mean error (where methods differ most)."""
    h, w = err_map.shape
    size = max(1, min(size, h, w))
    c = np.pad(np.cumsum(np.cumsum(err_map.astype(np.float64), 0), 1), ((1, 0), (1, 0)))
    sums = c[size:, size:] - c[:-size, size:] - c[size:, :-size] + c[:-size, :-size]
    y, x = np.unravel_index(int(np.argmax(sums)), sums.shape)
    return int(x), int(y), size, size


def _finite(v: float) -> bool:
    return v is not None and not math.isnan(v) and not math.isinf(v)


def _series(rows: list[ResultRow], methods: list[str], value) -> dict[str, list[tuple[float, float, int]]]:
    """method -> [(spp, mean over scenes of value(row), scene count)] from the ok rows."""
    out: dict[str, list[tuple[float, float, int]]] = {}
    for m in methods:
        pts = []
        for spp in sorted({r.spp for r in rows}):
            vals = [value(r) for r in rows if r.method == m and r.spp == spp and r.ok]
            vals = [v for v in vals if _finite(v)]
            if vals:
                pts.append((spp, float(np.mean(vals)), len(vals)))
        if pts:
            out[m] = pts
    return out


def _save(fig, path: Path) -> bytes:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    data = buf.getvalue()
    from lbf.fsutil import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return data


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # no display; must precede pyplot's import
    import matplotlib.pyplot as plt

    return plt


def plot_error_vs_spp(rows: list[ResultRow], methods: list[str], path: Path) -> bytes:
    """Mean relMSE over scenes against spp, one line per method (log-log). Saves ``path``; returns PNG bytes."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.2))
    for m, pts in _series(rows, methods, lambda r: r.relmse).items():
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=m)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("samples per pixel")
    ax.set_ylabel(f"mean relMSE (eps={RELMSE_EPSILON:g})")
    ax.set_title("Error against spp (lower is better)")
    ax.grid(True, which="both", alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))  # outside: lines stay visible
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def plot_quality_vs_time(rows: list[ResultRow], methods: list[str], path: Path) -> bytes:
    """Mean relMSE against mean total time (render time of the input + method time), one line per method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.2))
    total = lambda r: (r.render_time_s if _finite(r.render_time_s) else math.nan) + (  # noqa: E731
        r.time_s if _finite(r.time_s) else 0.0)
    times = _series(rows, methods, total)
    errs = _series(rows, methods, lambda r: r.relmse)
    for m, pts in times.items():
        e = dict((p[0], p[1]) for p in errs.get(m, []))
        xy = [(t, e[s]) for s, t, _ in pts if s in e and t > 0]
        if xy:
            ax.plot([p[0] for p in xy], [p[1] for p in xy], marker="o", label=m)
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    # 1-2-5 labels: default log labels either overlap or vanish on ranges under a decade
    ax.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("render time of the input + method time [s] (mean over scenes)")
    ax.set_ylabel(f"mean relMSE (eps={RELMSE_EPSILON:g})")
    ax.set_title("Quality against time (one point per spp level)")
    ax.grid(True, which="both", alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))  # outside: lines stay visible
    else:
        ax.text(0.5, 0.5, "no render timings in the manifest", ha="center", va="center", transform=ax.transAxes)
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)
