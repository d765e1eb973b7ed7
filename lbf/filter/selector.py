"""The learned blend of 'lbf-select': a small per-pixel MLP that corrects the soft minimum of the SURE estimates.

lbf.filter.selection weights the K candidates (the network's θ times each scale) by a soft minimum of their
box-averaged SURE estimates. Those estimates are noisy and biased in known ways (SURE leaves out the weights'
dependence on the colour; a box average mixes pixels across edges), so a blend driven by the true error does far
better than one driven by the estimate (docs/benchmarks.md). The selector learns that correction on training
data: its logits are the soft minimum's plus an MLP of per-pixel descriptors of the estimates at three smoothing
radii, of how much the candidates differ and of the noise level; its last layer starts at zero, so an untrained
selector is the soft minimum. It is trained by ``lbf train-selector`` for one LBF model (its file's SHA-256 is
recorded and checked) and runs here in numpy: no torch at inference.

File format (JSON, ``format`` = "lbf-selector", version 1): the scales, radii and τ it was trained with, the
feature standardisation (``mean`` / ``std``), ``base_scale`` and ``layers`` (weight (out, in), bias (out)) of
the MLP (ReLU between layers), ``model_sha256`` and free-form ``provenance``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lbf.errors import LbfError

FORMAT = "lbf-selector"
VERSION = 1
#: box radii of the estimates' descriptors; the soft minimum uses lbf.filter.selection.DEFAULT_RADIUS among them
FEATURE_RADII: tuple[int, ...] = (2, 5, 10)
#: radius of the box that smooths the candidate differences, the weight sums and the noise level
DETAIL_RADIUS = 2
#: the estimates' relative differences are clipped to ±this (a far worse candidate is far worse, however far)
DIFFERENCE_CLIP = 5.0
_EPS = 0.01  # relMSE's ε, as in lbf.filter.selection

#: pixels per chunk of the MLP's evaluation (bounds its hidden activations to a few MB)
_CHUNK = 1 << 16


class SelectorError(LbfError, ValueError):
    """A selector file that is missing, corrupt, of another format, or trained for another model."""


def feature_names(k: int, radii: tuple[int, ...] = FEATURE_RADII, soft_radius: int = 5) -> list[str]:
    """Names of selector_features' channels for ``k`` candidates, in order."""
    names: list[str] = []
    for r in radii:
        names += [f"sure_diff_r{r}_c{j}" for j in range(1, k)]
        if r == soft_radius:
            names.append(f"log_sure_level_r{r}")
    names.append(f"log_inverse_weight_r{DETAIL_RADIUS}")
    names += [f"log_candidate_diff_c{j}" for j in range(1, k)]
    names += [f"log_noise_level_r{DETAIL_RADIUS}", "log2_spp"]
    return names


def selector_features(outputs: np.ndarray, errors: np.ndarray, inverse_weights: np.ndarray,
                      color_var: np.ndarray, spp: np.ndarray | float, radii: tuple[int, ...] = FEATURE_RADII,
                      soft_radius: int = 5, tau: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel descriptors and the soft minimum's logits of K candidates.

    ``outputs`` (K, H, W, 3) the candidates (the first is the network's own θ), ``errors`` (K, H, W) their
    per-pixel SURE estimates (lbf.filter.selection.sure_error), ``inverse_weights`` (K, H, W) their 1/Σw,
    ``color_var`` (H, W, 3) the colour mean's variance, ``spp`` the samples per pixel (a number or an (H, W) map).
    Returns ((H, W, F) float32 features named by feature_names, (K, H, W) float32 logits
    -(ē_k - min ē) / (τ mean |ē|) of the estimates box-averaged over ``soft_radius``, which must be in ``radii``).
    """
    from lbf._compile_helper import wait_for
    from lbf._parallel import run
    from lbf.features._kernels import box_mean
    from lbf.filter._selector_kernels import descriptor_rows, detail_rows

    wait_for("selection")  # a cold cache's compile helper may be compiling these kernels

    k = len(outputs)
    if soft_radius not in radii:
        raise ValueError(f"the soft minimum's radius {soft_radius} must be one of the feature radii {radii}")
    outputs = np.ascontiguousarray(outputs, np.float32)
    h, w = outputs.shape[1:3]
    if outputs.shape != (k, h, w, 3) or np.shape(errors) != (k, h, w) or np.shape(inverse_weights) != (k, h, w) \
            or np.shape(color_var) != (h, w, 3):
        raise ValueError(f"candidates (K, H, W, 3) with errors and inverse weights (K, H, W) and colour variance "
                         f"(H, W, 3), got {outputs.shape}, {np.shape(errors)}, {np.shape(inverse_weights)} and "
                         f"{np.shape(color_var)}")
    # float32 throughout: the features are logs and clipped ratios, far coarser than its rounding
    errors = np.ascontiguousarray(errors, np.float32)
    boxed = np.stack([box_mean(errors, int(r)) for r in radii])
    maps = np.empty((k + 1, h, w), np.float32)
    run(detail_rows, h, outputs, np.ascontiguousarray(color_var, np.float32),
        np.ascontiguousarray(inverse_weights, np.float32), np.float32(_EPS), maps)
    detail = box_mean(maps, DETAIL_RADIUS)
    spp_feature = np.log2(np.maximum(np.asarray(spp, np.float32), np.float32(1.0))) - np.float32(3.5)
    names = feature_names(k, radii, soft_radius)
    feats = np.empty((h, w, len(names)), np.float32)
    base = np.empty((k, h, w), np.float32)
    run(descriptor_rows, h, boxed, list(radii).index(soft_radius), detail,
        np.ascontiguousarray(np.broadcast_to(spp_feature, (h, w)), np.float32), np.float32(tau),
        np.float32(DIFFERENCE_CLIP), feats, base)
    logs = [i for i, name in enumerate(names) if name.startswith("log_")]
    for lo, hi in _runs(logs):  # in place on column ranges (a fancy index would copy them out and back)
        np.log10(feats[..., lo:hi], out=feats[..., lo:hi])
    return feats, base


def _runs(indices: list[int]) -> list[tuple[int, int]]:
    """Sorted ``indices`` as half-open ranges of consecutive values: [8, 13, 14, 15] -> [(8, 9), (13, 16)]."""
    runs: list[tuple[int, int]] = []
    for i in indices:
        if runs and runs[-1][1] == i:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
    return runs


@dataclass(frozen=True)
class Selector:
    """A trained selector (see the module docstring); ``weights`` gives the blend of K candidates."""

    scales: tuple[float, ...]
    radii: tuple[int, ...]
    soft_radius: int
    tau: float
    mean: np.ndarray          # (F,) float32
    std: np.ndarray           # (F,) float32
    base_scale: float
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]  # ((out, in) float32, (out,) float32) each
    model_sha256: str
    provenance: dict

    def __post_init__(self) -> None:
        nf = len(feature_names(len(self.scales), self.radii, self.soft_radius))
        if self.mean.shape != (nf,) or self.std.shape != (nf,) or not np.all(self.std > 0):
            raise SelectorError(f"selector: feature standardisation must be ({nf},) with std > 0, got "
                                f"{self.mean.shape} / {self.std.shape}")
        width = nf
        for i, (w, b) in enumerate(self.layers):
            if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
                raise SelectorError(f"selector: layer {i} has weight {w.shape} and bias {b.shape}, "
                                    f"after a layer of width {width}")
            width = w.shape[0]
        if not self.layers or width != len(self.scales):
            raise SelectorError(f"selector: the last layer must give one logit per scale ({len(self.scales)}), "
                                f"got {width}")
        arrays = [self.mean, self.std] + [a for wb in self.layers for a in wb]
        if not all(np.all(np.isfinite(a)) for a in arrays) or not np.isfinite(self.base_scale):
            raise SelectorError("selector: non-finite parameters")

    def logits(self, features: np.ndarray, base: np.ndarray) -> np.ndarray:
        """(K, H, W) float32 logits from selector_features' (H, W, F) features and (K, H, W) soft-min logits."""
        h, w, nf = features.shape
        x = features.reshape(-1, nf)
        out = np.empty((x.shape[0], len(self.scales)), np.float32)
        for s in range(0, x.shape[0], _CHUNK):
            a = (x[s:s + _CHUNK] - self.mean) / self.std
            for i, (wt, b) in enumerate(self.layers):
                a = a @ wt.T + b
                if i + 1 < len(self.layers):
                    np.maximum(a, 0.0, out=a)
            out[s:s + _CHUNK] = a
        return out.T.reshape(-1, h, w) + np.float32(self.base_scale) * base

    def weights(self, features: np.ndarray, base: np.ndarray) -> np.ndarray:
        """(K, H, W) float32 per-pixel blend weights (softmax of logits; each pixel's sum to 1)."""
        z = self.logits(features, base)
        z = np.exp(z - z.max(axis=0))
        return z / z.sum(axis=0)

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "scales": list(self.scales), "radii": list(self.radii),
                "soft_radius": self.soft_radius, "tau": self.tau,
                "feature_names": feature_names(len(self.scales), self.radii, self.soft_radius),
                "mean": self.mean.tolist(), "std": self.std.tolist(), "base_scale": self.base_scale,
                "layers": [{"weight": w.tolist(), "bias": b.tolist()} for w, b in self.layers],
                "model_sha256": self.model_sha256, "provenance": self.provenance}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "selector") -> "Selector":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise SelectorError(f"{where}: not an lbf selector file (format {d.get('format') if isinstance(d, dict) else None!r})")
        if d.get("version") != VERSION:
            raise SelectorError(f"{where}: selector version {d.get('version')!r}, this lbf reads {VERSION}")
        try:
            sel = cls(scales=tuple(float(s) for s in d["scales"]), radii=tuple(int(r) for r in d["radii"]),
                      soft_radius=int(d["soft_radius"]), tau=float(d["tau"]),
                      mean=np.asarray(d["mean"], np.float32), std=np.asarray(d["std"], np.float32),
                      base_scale=float(d["base_scale"]),
                      layers=tuple((np.asarray(l["weight"], np.float32), np.asarray(l["bias"], np.float32))
                                   for l in d["layers"]),
                      model_sha256=str(d["model_sha256"]), provenance=dict(d.get("provenance", {})))
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, SelectorError):
                raise SelectorError(f"{where}: {e}") from None
            raise SelectorError(f"{where}: malformed selector ({type(e).__name__}: {e})") from None
        if list(d.get("feature_names", [])) != feature_names(len(sel.scales), sel.radii, sel.soft_radius):
            raise SelectorError(f"{where}: its features are not the ones this lbf computes")
        return sel


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    from lbf.fsutil import hash_file

    h = hashlib.sha256()
    hash_file(h, path)
    return h.hexdigest()


def selector_path_for(model_path: str | os.PathLike) -> Path:
    """Where a model's selector lives: beside it, ``NAME.selector.json`` for ``NAME.onnx``."""
    p = Path(model_path)
    return p.with_name(p.stem + ".selector.json")


def load_selector(path: str | os.PathLike, model_path: str | os.PathLike | None = None) -> Selector:
    """Read a selector file; with ``model_path``, check it was trained for that model (its SHA-256)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SelectorError(f"{path}: no such selector file") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise SelectorError(f"{path}: not valid JSON ({e})") from None
    sel = Selector.from_dict(data, str(path))
    if model_path is not None and sel.model_sha256 != file_sha256(model_path):
        raise SelectorError(f"{path}: trained for another model than {model_path} (SHA-256 differs); retrain it "
                            "with 'lbf train-selector --model ...' or blend by the soft minimum (selector='softmin')")
    return sel


def save_selector(path: str | os.PathLike, selector: Selector) -> None:
    """Write a selector file atomically (a temporary file renamed over the target)."""
    from lbf.fsutil import write_text_atomic

    write_text_atomic(path, json.dumps(selector.to_dict(), indent=1) + "\n")


def blend_with_selector(outputs: np.ndarray, errors: np.ndarray, inverse_weights: np.ndarray,
                        color_var: np.ndarray, spp: np.ndarray | float, selector: Selector) -> np.ndarray:
    """(H, W, 3) float32: the K candidates ``outputs`` (K, H, W, 3) blended per pixel by ``selector``'s weights
    (arguments as in selector_features)."""
    if len(outputs) != len(selector.scales):
        raise ValueError(f"{len(outputs)} candidates for a selector of {len(selector.scales)} scales")
    feats, base = selector_features(outputs, errors, inverse_weights, color_var, spp, selector.radii,
                                    selector.soft_radius, selector.tau)
    w = selector.weights(feats, base)
    blended = np.zeros(outputs.shape[1:], np.float32)
    for k in range(len(outputs)):
        blended += w[k][..., None] * outputs[k]
    return blended
