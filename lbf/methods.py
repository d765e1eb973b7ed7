"""Every denoiser, learned or classical, behind one shape: ``denoise(buffers) -> image``.

A method is a class with a ``name``, a ``needs_samples`` flag (per-sample
records must be loaded, RPF) and ``denoise(buffers: PixelBuffers) -> (H, W, 3) float32``.
It may declare ``reads``: the ``"feature.stat"`` keys (channels.stat_key) its ``denoise``
uses; ``lbf denoise`` then reads only those channels (buffers in part, PixelBuffers.loaded).
Without it every statistic is read. Classes are imported lazily, so ``lbf denoise --method
nlm`` never imports torch.
"""
from __future__ import annotations

import importlib
from typing import Any, Protocol, runtime_checkable

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers


@runtime_checkable
class Denoiser(Protocol):
    name: str
    needs_samples: bool

    def denoise(self, buffers: PixelBuffers) -> np.ndarray:
        """Return the (H, W, 3) float32 filtered colour of ``buffers``."""
        ...


@runtime_checkable
class ErrorEstimator(Protocol):
    """A method that can estimate its own residual error (drives adaptive sampling).

    ``error_estimate(buffers)`` returns an (H, W) float32 map >= 0 of the expected
    squared error of ``denoise(buffers)`` per pixel, relative like the loss and the
    relMSE metric: the mean over RGB of E[(out_c - true_c)^2] / (out_c^2 + eps), with
    eps = lbf.metrics.RELMSE_EPSILON and ``out`` the method's own output standing in
    for the unknown true colour. Finite everywhere.
    """

    def error_estimate(self, buffers: PixelBuffers) -> np.ndarray:
        ...


def has_error_estimate(method: object) -> bool:
    """True if ``method`` (an instance or a class) implements ErrorEstimator."""
    return callable(getattr(method, "error_estimate", None))


class NoisyInput:
    """The unfiltered noisy colour mean (the 'input' row of every table)."""

    name = "noisy"
    needs_samples = False
    reads = (ch.stat_key(ch.COLOR, ch.MEAN),)

    def denoise(self, buffers: PixelBuffers) -> np.ndarray:
        return buffers.color.copy()


#: method name -> "module:Class". Each class takes keyword options only.
METHODS: dict[str, str] = {
    "noisy": "lbf.methods:NoisyInput",
    "lbf": "lbf.inference.method:LBFDenoiser",
    "lbf-select": "lbf.inference.method:SelectingLBFDenoiser",
    "cbf": "lbf.inference.method:FixedThetaDenoiser",
    "oidn": "lbf.oidn:OIDNDenoiser",
    "nlm": "lbf.baselines.nlm:NLMDenoiser",
    "sure": "lbf.baselines.sure:SUREDenoiser",
    "lwr": "lbf.baselines.lwr:LWRDenoiser",
    "rpf": "lbf.baselines.rpf:RPFDenoiser",
    "amld": "lbf.baselines.amld:AMLDDenoiser",
    "rhf": "lbf.baselines.rhf:RHFDenoiser",

    "gem": "lbf.baselines.gem:GEMDenoiser",
    "rdfc": "lbf.baselines.rdfc:RDFCDenoiser",
    "nfor": "lbf.baselines.nfor:NFORDenoiser",
}


def method_class(name: str) -> type:
    """The class behind method ``name``; KeyError lists the known names."""
    if name not in METHODS:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    module, cls = METHODS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def method_reads(method: object) -> tuple[str, ...] | None:
    """The ``"feature.stat"`` keys a method (class or instance) declares it reads; None: all of them."""
    reads = getattr(method, "reads", None)
    return None if reads is None else tuple(reads)


#: What ``lbf denoise`` and lbf.api.denoise run when no method is named: the network with the learned per-pixel
#: blend of scaled θ (1.5x lbf's time at 720p; lbf's error is 10-21 % higher on held-out scenes; docs/benchmarks.md).
DEFAULT_METHOD = "lbf-select"
#: Methods that run an exported LBF network: they take the ``model`` option (None: the shipped model).
MODEL_METHODS: tuple[str, ...] = ("lbf", "lbf-select")
#: Methods whose ``denoise`` runs no numba kernel (the CLI then never imports numba).
NO_KERNEL_METHODS: tuple[str, ...] = ("noisy", "oidn")


def create_method(name: str, **options: Any) -> Denoiser:
    """Instantiate method ``name`` with keyword ``options``."""
    return method_class(name)(**options)
