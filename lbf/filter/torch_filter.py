"""The LBF filter in torch: evaluated at chosen pixels, differentiable in the per-pixel parameters θ.

For a centre pixel i with parameters θ_i (channels.THETA_NAMES order, plus THETA_NLM_COLOR for the
"nlm" variant) the output is ĉ_i = Σ_j w_ij c̄_j / Σ_j w_ij over the (2r+1)² window (neighbours
outside the image skipped), w_ij = exp(−e_ij),

    e_ij = θ0·‖p_i−p_j‖² + Σ_k θk·D_k(i,j) + colour term,
    p = the pixel centre (config.spatial "pixel") or the pixel's mean sample position ("mean_position":
        pixel centre + FilterInputs.screen_offset),
    D_k(i,j) = Σ_q∈k (f_iq − f_jq)² / max(floor, σ²_iq)            (centre variance only)
    colour term = λ·Σ_c (c_ic − c_jc)² / (1e-10 + σ²_ic + σ²_jc)     ("bilateral")
                = θ_colour·λ·Σ_c (c_ic − c_jc)² / (1e-10 + σ²_ic + σ²_jc)  ("bilateral_color", θ_colour the 7th θ)
                = θ_nlm · d²_nlm(i,j)                                  ("nlm", see nlm_color_distance)

and w_ij = 0 when e_ij >= config.exponent_cutoff (same rule as lbf.filter.fast).

Two backends compute exactly this (tested against each other and against hand-computed values):
- "numba" (default): lbf.filter._kernels, threads over the N pixels, per-pixel buffers only, on a packed
  copy of the image cached in its ImageTensors;
- "torch": torch ops chunked over window offsets, no tensor larger than ~CHUNK_ELEMENTS elements.
Both are a custom autograd Function with the backward written out (memory does not grow with N·(2r+1)²):
    ∂ĉ_i/∂θk = −Σ_j (w_ij/W_i)·D_k(i,j)·(c̄_j − ĉ_i),  W_i = Σ_j w_ij.
The torch backend recomputes the weights in its backward; the numba one, when θ needs a gradient, sums in
the same forward pass the moments S_k = Σ_j w_ij·D_k(i,j) and M_kc = Σ_j w_ij·D_k(i,j)·(c̄_jc − c̄_ic), so
its backward is Σ_j w_ij·D_k·(c̄_j − ĉ_i) = M_k − S_k·(ĉ_i − c̄_i), per pixel, with no second window pass.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import torch

from lbf import channels as ch
from lbf.filter import color_guard
from lbf.filter.blend import blend_torch
from lbf.filter.config import COLOR_VAR_EPS, FilterConfig, distance_color
from lbf.filter.demodulation import demodulated
from lbf.filter_inputs import FEATURE_CHANNELS, FilterInputs, group_slices

#: Upper bound on the elements of one chunk's largest temporary (neighbours × 13 feature channels).
CHUNK_ELEMENTS = 1 << 23


@dataclass(frozen=True)
class ImageTensors:
    """One image's filter inputs: flat (H·W, C) tensors (row-major pixel index y·W + x) for the torch
    backend and planar (C, H, W) numpy copies of the same dtype for the numba backend."""

    color: torch.Tensor        # (H*W, 3) noisy colour c̄
    color_var: torch.Tensor    # (H*W, 3) its variance
    features: torch.Tensor     # (H*W, 13) prefiltered features, SECONDARY_GROUPS order
    feature_var: torch.Tensor  # (H*W, 13) their variances
    height: int
    width: int
    screen_offset: torch.Tensor | None = None  # (H*W, 2) mean sample position − pixel centre (x, y), or None
    #: (H*W, 3) factor m of an albedo-demodulating config (lbf.filter.demodulation): the colour above is
    #: already divided by it, filter_pixels multiplies its outputs by it; None: built without demodulation
    remodulation: torch.Tensor | None = None
    #: (H*W,) 1.0 where a config with a colour guard raises θ_colour (to >= its color_guard_floor; the mask from
    #: lbf.filter.color_guard.guard_color), else 0;
    #: None: built without a guard
    color_guard: torch.Tensor | None = None
    planar: dict = field(default_factory=dict, repr=False, compare=False)  # name -> (C, H, W) ndarray
    _padded: dict = field(default_factory=dict, repr=False, compare=False)  # pad -> padded colour/var
    _packed: dict = field(default_factory=dict, repr=False, compare=False)  # (radius, mode) -> pack_image
    _distance: dict = field(default_factory=dict, repr=False, compare=False)  # mode -> compared colour/var
    _packed_pos: dict = field(default_factory=dict, repr=False, compare=False)  # radius -> pack_positions

    def noisy_color(self, index: torch.Tensor) -> torch.Tensor:
        """(N, 3) the noisy colour c̄ of the flat pixel indices ``index`` in its own units (remodulated)."""
        c = self.color[index]
        return c if self.remodulation is None else c * self.remodulation[index]

    @property
    def dtype(self) -> torch.dtype:
        return self.color.dtype

    def padded(self, pad: int) -> tuple[np.ndarray, np.ndarray]:
        """Replicate-padded planar colour and variance (3, H+2pad, W+2pad), cached per pad."""
        if pad not in self._padded:
            self._padded.clear()
            p = ((0, 0), (pad, pad), (pad, pad))
            self._padded[pad] = (np.pad(self.planar["color"], p, mode="edge"),
                                 np.pad(self.planar["color_var"], p, mode="edge"))
        return self._padded[pad]

    def distance(self, mode: str) -> dict:
        """The colour and variance the bilateral colour term compares (lbf.filter.config.distance_color) for
        ``mode``: flat (H·W, 3) tensors "color", "color_var" and their planar (3, H, W) arrays "planar_color",
        "planar_var"; for "linear" the image's own arrays. Cached per mode."""
        if mode not in self._distance:
            pl = self.planar
            dcol, dvar = distance_color(pl["color"], pl["color_var"], mode)

            def flat(a: np.ndarray) -> torch.Tensor:
                return torch.from_numpy(np.ascontiguousarray(np.moveaxis(a, 0, -1).reshape(-1, 3)))

            self._distance[mode] = ({"color": self.color, "color_var": self.color_var} if mode == "linear" else
                                    {"color": flat(dcol), "color_var": flat(dvar)})
            self._distance[mode].update(planar_color=dcol, planar_var=dvar)
        return self._distance[mode]

    def packed(self, radius: int, mode: str = "linear") -> np.ndarray:
        """The numba training kernels' packed copy (_kernels.pack_image) of the planar arrays, cached per radius
        and colour-distance mode (a training loop filters the same images every step)."""
        if (radius, mode) not in self._packed:
            from lbf.filter import _kernels

            self._packed.clear()
            pl, dist = self.planar, self.distance(mode)
            self._packed[radius, mode] = _kernels.pack_image(pl["color"], dist["planar_var"], pl["features"],
                                                             radius, dcol=dist["planar_color"])
        return self._packed[radius, mode]

    def packed_positions(self, radius: int) -> np.ndarray:
        """The screen offsets in the training kernels' block layout (_kernels.pack_positions), cached per radius."""
        if "screen_offset" not in self.planar:
            raise ValueError("spatial 'mean_position' needs FilterInputs.screen_offset (the buffers' screen feature)")
        if radius not in self._packed_pos:
            from lbf.filter import _kernels

            self._packed_pos.clear()
            self._packed_pos[radius] = _kernels.pack_positions(self.planar["screen_offset"], radius)
        return self._packed_pos[radius]


def image_tensors(inputs: FilterInputs, dtype: torch.dtype = torch.float32,
                  config: FilterConfig | None = None) -> ImageTensors:
    """Wrap ``inputs`` (float32 HWC arrays) as tensors of ``dtype`` (float32 or float64) for filter_pixels.

    A ``config`` with albedo_demodulation stores the demodulated colour and its factor (filter_pixels
    refuses a demodulating config on tensors built without it, and the reverse); one with a colour guard
    stores its mask (the same rule)."""
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    guard = (color_guard.guard_mask(color_guard.guard_color(inputs, config), config.color_guard_radius,
                                    config.color_guard_threshold)
             if color_guard.guards(config) else None)  # from the colour before demodulation, as apply_filter
    inputs, remodulation = demodulated(inputs, config)
    h, w = inputs.height, inputs.width
    npdt = np.float32 if dtype == torch.float32 else np.float64

    def flat(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a.reshape(h * w, a.shape[-1]), dtype=npdt))

    def planar(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.moveaxis(a, -1, 0), dtype=npdt)

    names = {"color": inputs.color, "color_var": inputs.color_var, "features": inputs.features,
             "feature_var": inputs.feature_var}
    off = inputs.screen_offset
    if off is not None:
        names["screen_offset"] = off
    return ImageTensors(flat(inputs.color), flat(inputs.color_var), flat(inputs.features),
                        flat(inputs.feature_var), h, w, None if off is None else flat(off),
                        None if remodulation is None else flat(remodulation),
                        None if guard is None else torch.from_numpy(guard.reshape(-1).astype(npdt)),
                        planar={k: planar(v) for k, v in names.items()})


def _group_matrix(dtype: torch.dtype) -> torch.Tensor:
    """(13, 5) 0/1 matrix summing feature channels into their SECONDARY_GROUPS."""
    g = torch.zeros(FEATURE_CHANNELS, len(ch.SECONDARY_GROUPS), dtype=dtype)
    for k, sl in enumerate(group_slices().values()):
        g[sl, k] = 1
    return g


def window_offsets(radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(dy, dx) LongTensors of the (2r+1)² window offsets, row-major (dy outer)."""
    r = torch.arange(-radius, radius + 1)
    dy, dx = torch.meshgrid(r, r, indexing="ij")
    return dy.reshape(-1), dx.reshape(-1)


def _chunks(total: int, per_item: int, n: int) -> list[tuple[int, int]]:
    step = max(1, CHUNK_ELEMENTS // max(1, per_item * n))
    return [(k, min(total, k + step)) for k in range(0, total, step)]


def nlm_color_distance(img: ImageTensors, ys: torch.Tensor, xs: torch.Tensor, config: FilterConfig,
                       *, backend: str = "numba") -> torch.Tensor:
    """NL-means colour distance d²(i, j) of every pixel i=(ys, xs) to every window neighbour j.

    d² = max(0, mean over channels c and patch offsets s of
             [(u_{i+s} − u_{j+s})² − (V_{i+s} + min(V_{i+s}, V_{j+s}))] / (1e-10 + V_{i+s} + V_{j+s})),
    u the colour, V its variance (Rousselle et al. 2012), patch (2·nlm_patch_radius+1)²; patch
    pixels outside the image are clamped to the border. Returns (N, (2r+1)²) in window_offsets order,
    values for neighbours outside the image are meaningless (the filter skips them). Independent of θ,
    so a training loop that reuses a pixel set can compute it once and pass it to filter_pixels.
    """
    _check_backend(backend)
    ys, xs = ys.long().reshape(-1), xs.long().reshape(-1)
    if backend == "torch":
        return _nlm_distance_torch(img, ys, xs, config)
    from lbf.filter import _kernels

    pad = config.radius + config.nlm_patch_radius
    cp, vp = img.padded(pad)
    out = np.empty((ys.shape[0], config.window ** 2), cp.dtype)
    _kernels.nlm_distance(cp, vp, pad, ys.numpy(), xs.numpy(), config.radius, config.nlm_patch_radius,
                          cp.dtype.type(COLOR_VAR_EPS), out)
    return torch.from_numpy(out)


@torch.no_grad()
def _nlm_distance_torch(img: ImageTensors, ys: torch.Tensor, xs: torch.Tensor, config: FilterConfig) -> torch.Tensor:
    h, w = img.height, img.width
    pr = config.nlm_patch_radius
    sy, sx = window_offsets(pr)
    dy, dx = window_offsets(config.radius)
    ys, xs = ys.long(), xs.long()
    n, p = ys.shape[0], sy.shape[0]
    py = (ys[:, None] + sy[None, :])                        # (N, P) patch rows of i (unclamped)
    px = (xs[:, None] + sx[None, :])
    ci_idx = py.clamp(0, h - 1) * w + px.clamp(0, w - 1)
    ui = img.color[ci_idx]                                  # (N, P, 3)
    vi = img.color_var[ci_idx]
    out = torch.empty(n, dy.shape[0], dtype=img.dtype)
    for k0, k1 in _chunks(dy.shape[0], p * 3, n):
        qy = (py[:, None, :] + dy[None, k0:k1, None]).clamp(0, h - 1)   # (N, M, P)
        qx = (px[:, None, :] + dx[None, k0:k1, None]).clamp(0, w - 1)
        idx = qy * w + qx
        uj = img.color[idx]                                 # (N, M, P, 3)
        vj = img.color_var[idx]
        vsum = vi[:, None] + vj
        term = ((ui[:, None] - uj) ** 2 - (vi[:, None] + torch.minimum(vi[:, None], vj))) / (COLOR_VAR_EPS + vsum)
        out[:, k0:k1] = term.mean(dim=(2, 3)).clamp_min(0)
    return out


def _centre(img: ImageTensors, ys: torch.Tensor, xs: torch.Tensor, config: FilterConfig) -> dict:
    i = ys * img.width + xs
    return {
        "idx": i,
        "f": img.features[i],
        "a": 1.0 / img.feature_var[i].clamp_min(config.feature_var_floor),
        "c": img.color[i],
        "v": img.color_var[i],
        "dist": img.distance(config.color_distance),  # what the bilateral colour term compares
    }


def _chunk_terms(img: ImageTensors, ys: torch.Tensor, xs: torch.Tensor, cen: dict, dy: torch.Tensor,
                 dx: torch.Tensor, nlm: torch.Tensor | None, config: FilterConfig, gmat: torch.Tensor):
    """For offsets (dy, dx) of one chunk: D (N, M, K) multiplying θ, const (N, M) colour term not
    multiplied by θ, valid (N, M) neighbour-inside mask and the neighbour colours (N, M, 3)."""
    h, w = img.height, img.width
    jy = ys[:, None] + dy[None, :]
    jx = xs[:, None] + dx[None, :]
    valid = (jy >= 0) & (jy < h) & (jx >= 0) & (jx < w)
    j = (jy.clamp(0, h - 1) * w + jx.clamp(0, w - 1))
    fj = img.features[j]                                          # (N, M, 13)
    dfeat = ((cen["f"][:, None, :] - fj) ** 2 * cen["a"][:, None, :]) @ gmat  # (N, M, 5)
    if config.spatial == "mean_position":
        if img.screen_offset is None:
            raise ValueError("spatial 'mean_position' needs FilterInputs.screen_offset (the buffers' screen feature)")
        oi, oj = img.screen_offset[cen["idx"]][:, None, :], img.screen_offset[j]
        ddx = dx.to(img.dtype)[None, :] + (oj[..., 0] - oi[..., 0])  # p_j − p_i
        ddy = dy.to(img.dtype)[None, :] + (oj[..., 1] - oi[..., 1])
        s2 = (ddx * ddx + ddy * ddy)[..., None]
    else:
        s2 = (dy * dy + dx * dx).to(img.dtype)[None, :, None].expand(ys.shape[0], -1, 1)
    cols = [s2, dfeat]
    cj = img.color[j]
    if config.variant == "nlm":
        cols.append(nlm[..., None])
        const = None
    else:
        dist, i = cen["dist"], cen["idx"]
        uj, vj = dist["color"][j], dist["color_var"][j]
        const = config.color_coefficient * ((dist["color"][i][:, None, :] - uj) ** 2
                                             / (COLOR_VAR_EPS + dist["color_var"][i][:, None, :] + vj)).sum(-1)
        if config.variant == "bilateral_color":  # the colour term times θ_colour: one more D column
            cols.append(const[..., None])
            const = None
    return torch.cat(cols, dim=-1), const, valid, cj


def _weights(d: torch.Tensor, const: torch.Tensor | None, valid: torch.Tensor, theta: torch.Tensor,
             cutoff: float) -> torch.Tensor:
    e = torch.einsum("nmk,nk->nm", d, theta)
    if const is not None:
        e = e + const
    keep = valid & (e < cutoff)
    return torch.where(keep, torch.exp(-e), torch.zeros((), dtype=e.dtype))


class _FilterFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, theta, img, ys, xs, config, nlm):  # type: ignore[override]
        dy, dx = window_offsets(config.radius)
        gmat = _group_matrix(img.dtype)
        cen = _centre(img, ys, xs, config)
        n = ys.shape[0]
        num = torch.zeros(n, 3, dtype=img.dtype)
        den = torch.zeros(n, dtype=img.dtype)
        for k0, k1 in _chunks(dy.shape[0], FEATURE_CHANNELS, n):
            d, const, valid, cj = _chunk_terms(img, ys, xs, cen, dy[k0:k1], dx[k0:k1],
                                               None if nlm is None else nlm[:, k0:k1], config, gmat)
            wgt = _weights(d, const, valid, theta, config.exponent_cutoff)
            num += torch.einsum("nm,nmc->nc", wgt, cj)
            den += wgt.sum(1)
        out = num / den[:, None]
        ctx.save_for_backward(theta, out, den, ys, xs, *(() if nlm is None else (nlm,)))
        ctx.img, ctx.config = img, config
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        theta, out, den, ys, xs, *rest = ctx.saved_tensors
        nlm = rest[0] if rest else None
        img, config = ctx.img, ctx.config
        dy, dx = window_offsets(config.radius)
        gmat = _group_matrix(img.dtype)
        cen = _centre(img, ys, xs, config)
        grad = torch.zeros_like(theta)
        for k0, k1 in _chunks(dy.shape[0], FEATURE_CHANNELS, ys.shape[0]):
            d, const, valid, cj = _chunk_terms(img, ys, xs, cen, dy[k0:k1], dx[k0:k1],
                                               None if nlm is None else nlm[:, k0:k1], config, gmat)
            wgt = _weights(d, const, valid, theta, config.exponent_cutoff)
            hh = ((cj - out[:, None, :]) * grad_out[:, None, :]).sum(-1)   # (N, M)
            grad -= torch.einsum("nm,nmk->nk", wgt * hh, d)
        grad /= den[:, None]
        return grad, None, None, None, None, None


BACKENDS = ("numba", "torch")


def _check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")


def _numba_task(img: ImageTensors, ys: torch.Tensor, xs: torch.Tensor, theta: np.ndarray, config: FilterConfig,
                nlm: torch.Tensor | None, grad: bool) -> tuple[tuple, np.ndarray, np.ndarray, np.ndarray]:
    """One image's kernel call for lbf._parallel.run_many, and the arrays it fills: out (N, 3), den (N,) and,
    with ``grad``, the moments (N, K, 4) [S_k, M_k0, M_k1, M_k2] (else (1, K, 4))."""
    from lbf.filter import _kernels

    pl = img.planar
    if not pl:
        raise ValueError("ImageTensors has no planar arrays: build it with image_tensors(inputs, dtype)")
    npdt = pl["color"].dtype
    dt = npdt.type
    r = config.radius
    pk = img.packed(r, config.color_distance)
    win = config.window
    if nlm is not None:  # (N, (2r+1)^2) -> (N, 2r+1, chunks·CHUNK): one zero-padded row per window row
        ndist = np.zeros((nlm.shape[0], win, _kernels.row_chunks(r) * _kernels.CHUNK), npdt)
        ndist[:, :, :win] = nlm.numpy().reshape(-1, win, win)
    else:
        ndist = np.zeros(_kernels.CHUNK, npdt)
    n, k = theta.shape
    out = np.empty((n, 3), npdt)
    den = np.empty(n, npdt)
    mom = np.empty((n if grad else 1, k, 4), npdt)
    meanpos = config.spatial == "mean_position"
    # A 4-d placeholder of the packed positions' type when unused: one compiled signature per variant and
    # dtype then serves both spatial terms (a 1-d one compiled every kernel body a second time).
    pp = img.packed_positions(r) if meanpos else np.zeros((1, 1, 1, 1), npdt)
    task = (_kernels.KERNELS[config.variant], n,
            (pk, ys.numpy(), xs.numpy(), theta, r, dt(config.color_coefficient), dt(config.feature_var_floor),
             dt(COLOR_VAR_EPS), dt(config.exponent_cutoff), pl["feature_var"], ndist, out, den, mom, grad, pp,
             meanpos))
    return task, out, den, mom


class _NumbaFilterFunction(torch.autograd.Function):
    """Same maths as _FilterFunction for a batch of images (one θ tensor each): one forward kernel call per
    image (lbf.filter._kernels), all run together on lbf._parallel's threads, that also sums the backward's
    moments when θ needs a gradient, and a per-pixel backward from them."""

    @staticmethod
    def forward(ctx, imgs, yss, xss, config, nlms, grad, *thetas):  # type: ignore[override]
        from lbf import _parallel

        tasks, outs, dens, moms = zip(*(
            _numba_task(img, ys, xs, np.ascontiguousarray(th.detach().numpy()), config, nlm, grad)
            for img, ys, xs, th, nlm in zip(imgs, yss, xss, thetas, nlms)))
        _parallel.run_many(tasks)
        outs = [torch.from_numpy(o) for o in outs]
        if grad:
            ctx.save_for_backward(*outs, *map(torch.from_numpy, dens), *map(torch.from_numpy, moms), *yss, *xss)
            ctx.imgs = imgs
        ctx.grad = grad
        return tuple(o.clone() for o in outs)

    @staticmethod
    def backward(ctx, *grad_outs):  # type: ignore[override]
        if not ctx.grad:
            raise RuntimeError("filter_pixels was called without a gradient for theta")
        m = len(ctx.imgs)
        saved = ctx.saved_tensors
        grads = []
        for i, img in enumerate(ctx.imgs):
            out, den, mom, ys, xs = (saved[i + j * m] for j in range(5))
            g = grad_outs[i].to(out.dtype)
            delta = out - img.color[ys * img.width + xs]                       # ĉ_i − c̄_i (N, 3)
            h = mom[..., 1:] - mom[..., :1] * delta[:, None, :]                # Σ_j w D_k (c̄_j − ĉ_i) (N, K, 3)
            grads.append(-(h * g[:, None, :]).sum(-1) / den[:, None])
        return (None, None, None, None, None, None, *grads)


def _checked(img: ImageTensors, ys: torch.Tensor, xs: torch.Tensor, theta: torch.Tensor, config: FilterConfig,
             color_dist: torch.Tensor | None, backend: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """filter_pixels' argument checks: (ys, xs) as flat LongTensors, and the nlm variant's colour distances."""
    ys, xs = ys.long().reshape(-1).contiguous(), xs.long().reshape(-1).contiguous()
    n = ys.shape[0]
    if theta.shape != (n, config.num_theta):
        raise ValueError(f"theta has shape {tuple(theta.shape)}, expected ({n}, {config.num_theta}) "
                         f"for the {config.variant!r} variant")
    if theta.dtype != img.dtype:
        raise ValueError(f"theta dtype {theta.dtype} differs from the image tensors' {img.dtype}")
    if n and (int(ys.min()) < 0 or int(ys.max()) >= img.height or int(xs.min()) < 0 or int(xs.max()) >= img.width):
        raise ValueError(f"pixel coordinates outside the {img.height}x{img.width} image")
    nlm = None
    if config.variant == "nlm":
        nlm = color_dist if color_dist is not None else nlm_color_distance(img, ys, xs, config, backend=backend)
        if nlm.shape != (n, config.window ** 2):
            raise ValueError(f"color_dist has shape {tuple(nlm.shape)}, expected ({n}, {config.window ** 2})")
        nlm = nlm.to(img.dtype).contiguous()
    return ys, xs, nlm


def filter_pixels(img: ImageTensors, ys: torch.Tensor, xs: torch.Tensor, theta: torch.Tensor,
                  config: FilterConfig, *, color_dist: torch.Tensor | None = None,
                  backend: str = "numba") -> torch.Tensor:
    """Filtered colour (N, 3) at pixels (ys[n], xs[n]) with per-pixel parameters theta (N, K).

    ``ys``, ``xs``: LongTensor(N) pixel coordinates inside the image; ``theta`` of img's dtype, K =
    config.num_theta, order config.theta_names. Differentiable in theta only.
    ``color_dist``: optional precomputed nlm_color_distance(img, ys, xs, config) for the "nlm" variant.
    ``backend``: "numba" (default; parallel CPU kernels, per-pixel memory only) or "torch" (pure torch
    ops chunked over window offsets; the reference the numba kernels are tested against).
    """
    return filter_pixels_batch([img], [ys], [xs], [theta], config,
                               color_dists=None if color_dist is None else [color_dist], backend=backend)[0]


def _refuse_tensors_of_another_config(img: ImageTensors, config: FilterConfig) -> None:
    """ValueError unless ``img`` was built (image_tensors) for what ``config`` does to the inputs."""
    for wanted, built, missing, extra in (
            (config.albedo_demodulation, img.remodulation is not None,
             "demodulates the albedo but the image tensors were built without it",
             "does not demodulate the albedo but the image tensors were built for a config that does"),
            (color_guard.guards(config), img.color_guard is not None,
             "guards the colour weight but the image tensors were built without the guard",
             "has no colour guard but the image tensors were built for a config that has one")):
        if wanted != built:
            raise ValueError(f"the filter config {missing if wanted else extra}: pass the config to image_tensors")


def filter_pixels_batch(imgs: Sequence[ImageTensors], yss: Sequence[torch.Tensor], xss: Sequence[torch.Tensor],
                        thetas: Sequence[torch.Tensor], config: FilterConfig, *,
                        color_dists: Sequence[torch.Tensor | None] | None = None,
                        backend: str = "numba") -> list[torch.Tensor]:
    """:func:`filter_pixels` for several images at once: entry i is ``filter_pixels(imgs[i], yss[i], xss[i],
    thetas[i], config, color_dist=color_dists[i])``, the same values bit for bit. The numba backend runs every
    image's pixels in one go on lbf._parallel's threads (a training step's 8 images of 512 pixels each keep
    both cores busy instead of stopping at each image's end); the torch backend filters them one by one.
    """
    _check_backend(backend)
    m = len(imgs)
    if not (len(yss) == len(xss) == len(thetas) == m) or (color_dists is not None and len(color_dists) != m):
        raise ValueError("filter_pixels_batch needs one ys, xs, theta (and color_dist) per image")
    dists = [None] * m if color_dists is None else list(color_dists)
    for img in imgs:
        _refuse_tensors_of_another_config(img, config)
    checked = [_checked(img, ys, xs, th, config, d, backend)
               for img, ys, xs, th, d in zip(imgs, yss, xss, thetas, dists)]
    blended = config.noisy_blend
    if blended:  # the kernels filter with the other θ; the blend comes last (lbf.filter.blend)
        betas = [th[:, -1] for th in thetas]
        thetas = [th[:, :-1] for th in thetas]
        config = replace(config, noisy_blend=False)
    if color_guard.guards(config):  # θ_colour >= the floor at guarded pixels; the gradient flows where it is not raised
        floor = color_guard.guard_floor(config)
        thetas = [torch.cat([th[:, :6], torch.maximum(th[:, 6:7], img.color_guard[ys * img.width + xs][:, None] * floor)],
                            1)
                  for th, img, (ys, xs, _) in zip(thetas, imgs, checked)]
    if backend == "torch":
        outs = [_FilterFunction.apply(th, img, ys, xs, config, nlm)
                for img, th, (ys, xs, nlm) in zip(imgs, thetas, checked)]
    elif m == 0:
        return []
    else:
        grad = torch.is_grad_enabled() and any(th.requires_grad for th in thetas)
        outs = list(_NumbaFilterFunction.apply(list(imgs), [c[0] for c in checked], [c[1] for c in checked],
                                               config, [c[2] for c in checked], grad, *thetas))
    if config.albedo_demodulation:
        outs = [out * img.remodulation[ys * img.width + xs] for out, img, (ys, xs, _) in zip(outs, imgs, checked)]
    if not blended:
        return outs
    return [blend_torch(out, img.noisy_color(ys * img.width + xs), beta)
            for out, img, beta, (ys, xs, _) in zip(outs, imgs, betas, checked)]


def filter_image(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig,
                 dtype: torch.dtype = torch.float64, backend: str = "numba") -> np.ndarray:
    """Whole-image reference evaluation (for tests / small images): (H, W, 3) float32 from theta (H, W, K)."""
    img = image_tensors(inputs, dtype, config)
    ys, xs = torch.meshgrid(torch.arange(img.height), torch.arange(img.width), indexing="ij")
    th = torch.from_numpy(np.ascontiguousarray(theta.reshape(-1, theta.shape[-1]))).to(dtype)
    with torch.no_grad():
        out = filter_pixels(img, ys.reshape(-1), xs.reshape(-1), th, config, backend=backend)
    return out.reshape(img.height, img.width, 3).to(torch.float32).numpy()
