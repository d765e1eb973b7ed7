"""Export a trained LBF network to ONNX for torch-free inference (lbf.inference.onnx_model reads it).

The graph takes ``features`` float32 (1, F, H, W), the raw secondary features (F = 36, 42 with colour features),
and returns ``theta`` float32 (1, K, H, W); H and W are dynamic. The per-pixel
MLP becomes a chain of 1x1 convolutions, with the input standardisation
z = (v - mu) / (sigma + 1e-6) folded into the first one:
W' = W / (sigma + 1e-6) (per input column), b' = b - W' mu.
The activations use LBFNet's caps (lbf.model constants: sigmoid input in
[-10, 80], softplus input <= 10); tests compare the graph with LBFNet.forward.

metadata_props carry the feature list, theta names, filter config, a digest
of the training config, the opset and the project version (keys in
lbf.inference.onnx_model).
"""
from __future__ import annotations

import io
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lbf import __version__
from lbf.errors import LbfError
from lbf.filter.config import FilterConfig
from lbf.fsutil import atomic_path
from lbf.inference import onnx_model as om
from lbf.model import SIGMOID_CLAMP, SOFTPLUS_CAP, STD_EPS, LBFNet
from lbf.train import checkpoint
from lbf.train.checkpoint import validate_checkpoint

#: Default ONNX opset (onnxruntime 1.32 runs up to 28; 17 is widely supported and has all ops we use).
DEFAULT_OPSET = 17


class ExportError(LbfError, ValueError):
    """A checkpoint cannot be exported (one-line message naming the problem)."""


def checkpoint_path(run: str | os.PathLike, which: str = "best") -> Path:
    """RUN/checkpoints/{best,last}.pt, or ``which`` itself when it is a path; ``run`` may be a .pt file."""
    run = Path(run)
    if which in ("best", "last"):
        if run.is_file():
            return run
        path = run / "checkpoints" / f"{which}.pt"
    else:
        path = Path(which)
    if not path.is_file():
        raise ExportError(f"{path}: no such checkpoint")
    return path


def _linears(net: LBFNet) -> list[nn.Linear]:
    """The net's affine layers, input to output."""
    return list(net.hidden_layers) + [net.output]


class ConvMLP(nn.Module):
    """LBFNet as 1x1 convolutions on NCHW with the standardisation folded in: (1, F, H, W) -> (1, K, H, W)."""

    def __init__(self, net: LBFNet) -> None:
        super().__init__()
        layers = _linears(net)
        mean, std = net.feature_mean.detach(), net.feature_std.detach()
        scale = torch.where(net.constant_features(), 0.0, 1.0 / (std.double() + STD_EPS))  # as LBFNet.standardise
        convs = []
        for i, lin in enumerate(layers):
            w = lin.weight.detach().double()
            b = lin.bias.detach().double() if lin.bias is not None else torch.zeros(lin.out_features, dtype=torch.float64)
            if i == 0:  # fold z = (v - mu) * scale into the first layer, in float64 to keep 1e-7 accuracy
                w = w * scale[None, :]
                b = b - w @ mean.double()
            conv = nn.Conv2d(lin.in_features, lin.out_features, kernel_size=1)
            with torch.no_grad():
                conv.weight.copy_(w.float()[:, :, None, None])
                conv.bias.copy_(b.float())
            convs.append(conv)
        self.layers = nn.ModuleList(convs)
        # LBFNet's theta_floor, (1, K, 1, 1); None keeps the graph of a model without one unchanged
        self.theta_floor = (net.theta_floor.detach().float().reshape(1, -1, 1, 1).clone()
                            if net.has_theta_floor else None)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        # The same caps as LBFNet.forward (lbf.model constants); the export test compares the two.
        x = features
        for conv in self.layers[:-1]:
            x = torch.sigmoid(conv(x).clamp(*SIGMOID_CLAMP))
        theta = nn.functional.softplus(self.layers[-1](x).clamp(max=SOFTPLUS_CAP))
        return theta if self.theta_floor is None else theta + self.theta_floor


def build_metadata(ckpt: dict[str, Any], config: FilterConfig, net: LBFNet, opset: int) -> dict[str, str]:
    """metadata_props of an exported model (string values)."""
    arch = {k: v for k, v in net.init_kwargs.items() if k not in ("feature_mean", "feature_std")}
    meta = {
        om.KEY_FORMAT: om.FORMAT,
        om.KEY_FEATURES: json.dumps(list(checkpoint.feature_config_of(ckpt).feature_names)),
        om.KEY_THETA: json.dumps(list(config.theta_names)),
        om.KEY_FILTER: om.canonical_json(_config_dict(config)),
        om.KEY_TRAIN_DIGEST: checkpoint.config_digest(dict(ckpt["train_config"])),
        om.KEY_VERSION: __version__,
        om.KEY_OPSET: str(int(opset)),
        om.KEY_ARCH: json.dumps(arch, default=lambda v: list(v) if isinstance(v, tuple) else str(v)),
    }
    if "feature_config" in ckpt:  # the preprocessing (lbf.features.config); absent: the defaults
        from lbf.config import config_to_dict

        meta[om.KEY_FEATURE_CONFIG] = om.canonical_json(config_to_dict(checkpoint.feature_config_of(ckpt)))
    if "train_config_digest" in ckpt:  # training's own digest (resumable fields excluded), for cross-reference
        meta["lbf.train_run_digest"] = str(ckpt["train_config_digest"])
    return meta


def _config_dict(config: FilterConfig) -> dict[str, Any]:
    from lbf.config import config_to_dict

    return config_to_dict(config)


def export_checkpoint(ckpt: dict[str, Any], out: str | os.PathLike, opset: int = DEFAULT_OPSET,
                      where: str = "checkpoint") -> dict[str, str]:
    """Write ``out`` (.onnx, atomically) from a training checkpoint dict; returns the metadata written."""
    from lbf.errors import require

    onnx = require("onnx", "ONNX export")

    net, config = validate_checkpoint(ckpt, where)
    net = net.eval()
    module = ConvMLP(net).eval()
    dummy = torch.zeros(1, int(net.init_kwargs["n_inputs"]), 8, 8)
    buf = io.BytesIO()
    # dynamo=False: the default exporter needs onnxscript, which is not installed; its deprecation notice is noise here.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, (dummy,), buf, input_names=[om.INPUT_NAME], output_names=[om.OUTPUT_NAME],
                          dynamic_axes={om.INPUT_NAME: {2: "height", 3: "width"},
                                        om.OUTPUT_NAME: {2: "height", 3: "width"}},
                          opset_version=int(opset), dynamo=False, do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    meta = build_metadata(ckpt, config, net, opset)
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    proto.producer_name, proto.producer_version = "lbf", __version__
    proto.doc_string = ("LBF filter-parameter network: raw secondary features (1,F,H,W) -> theta (1,K,H,W); "
                        "see lbf.inference.onnx_model")
    onnx.checker.check_model(proto)
    with atomic_path(out, suffix=".onnx") as tmp:
        onnx.save(proto, str(tmp))
    return meta


def verify_export(net: LBFNet, onnx_path: str | os.PathLike, height: int = 17, width: int = 23,
                  seed: int = 0) -> float:
    """Max relative error of onnxruntime vs LBFNet.forward on random features around the training statistics."""
    from lbf.inference.onnx_model import ThetaModel

    mean, std = net.feature_mean.detach().double().numpy(), net.feature_std.detach().double().numpy()
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((height, width, int(net.init_kwargs["n_inputs"])))
    raw = (mean + 2.0 * z * std).astype(np.float32)  # +-2 sigma: saturating and linear regions
    got = ThetaModel(onnx_path, threads=1).predict(raw)
    with torch.no_grad():
        want = net.eval()(torch.from_numpy(raw.reshape(-1, raw.shape[-1]))).numpy().reshape(height, width, -1)
    return float(np.max(np.abs(got - want) / np.maximum(np.abs(want), 1e-6)))
