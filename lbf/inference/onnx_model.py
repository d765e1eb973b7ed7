"""The exported LBF network under onnxruntime: secondary features (H, W, F) -> filter parameters (H, W, K).

Never imports torch. The .onnx file written by ``lbf export`` carries its own
description in ``metadata_props`` (keys below); a model whose feature list,
theta names or count disagree with this code is refused with ModelError.

Graph contract: input ``features`` float32 (1, F, H, W), raw (not standardised)
secondary features in the order the model's feature config names (FeatureConfig.feature_names: the 36 of
channels.SECONDARY_FEATURE_NAMES, F = 42 with the colour features); output ``theta``
float32 (1, K, H, W), K = FilterConfig.num_theta, channels.THETA_NAMES order
(+ channels.THETA_NLM_COLOR for the nlm variant). H and W are dynamic.
"""
from __future__ import annotations

from lbf.errors import LbfError, one_line

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


#: Format tag of the graph + metadata layout below; bump on an incompatible change.
FORMAT = "lbf-theta-mlp/1"
INPUT_NAME = "features"
OUTPUT_NAME = "theta"

# metadata_props keys (all values are strings; lists and dicts as JSON).
KEY_FORMAT = "lbf.format"
KEY_FEATURES = "lbf.feature_names"            # JSON list, network-input order
KEY_THETA = "lbf.theta_names"                 # JSON list, network-output order
KEY_FILTER = "lbf.filter_config"              # JSON dict of lbf.filter.config.FilterConfig
KEY_TRAIN_DIGEST = "lbf.train_config_sha256"  # sha256 of the training config, canonical JSON
KEY_VERSION = "lbf.version"                   # project version that exported the model
KEY_OPSET = "lbf.opset"
KEY_ARCH = "lbf.architecture"                 # JSON of LBFNet.init_kwargs without the statistics
#: JSON dict of lbf.features.config.FeatureConfig (the preprocessing the network was trained on); optional:
#: models exported before it existed used the defaults
KEY_FEATURE_CONFIG = "lbf.feature_config"
#: predict() pads rows to a multiple of this many pixels. onnxruntime's vector kernels can round a pixel
#: differently (1 ulp) depending on its position in the flattened batch; with padded rows a pixel's position
#: modulo 64 is its column modulo 64, so tiles whose origins are multiples of 64 reproduce the untiled theta
#: bit for bit.
COLUMN_ALIGN = 64
REQUIRED_KEYS = (KEY_FORMAT, KEY_FEATURES, KEY_THETA, KEY_FILTER, KEY_TRAIN_DIGEST, KEY_VERSION, KEY_OPSET)


class ModelError(LbfError, ValueError):
    """An ONNX model is missing, unreadable or does not match this code (one-line message)."""


def canonical_json(obj: Any) -> str:
    """The JSON text that digests are taken of: sorted keys, no whitespace."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def first_difference(got: tuple[str, ...], want: tuple[str, ...]) -> str:
    """Human-readable description of where two name lists first differ."""
    if len(got) != len(want):
        head = f"{len(got)} names, this code has {len(want)}"
    else:
        head = f"{len(got)} names"
    for i, (a, b) in enumerate(zip(got, want)):
        if a != b:
            return f"{head}; first difference at index {i}: {a!r} vs {b!r}"
    return head


@dataclass(frozen=True)
class ModelInfo:
    """What an exported model says about itself (validated against this code)."""

    path: str
    feature_names: tuple[str, ...]
    theta_names: tuple[str, ...]
    filter_config: Any  # lbf.filter.config.FilterConfig
    train_config_sha256: str
    version: str
    opset: int
    metadata: dict[str, str]
    feature_config: Any = None  # lbf.features.config.FeatureConfig (the defaults when the metadata has none)


def parse_metadata(meta: dict[str, str], where: str) -> ModelInfo:
    """Validate an exported model's metadata_props; raise ModelError naming the problem."""
    from lbf.config import config_from_dict
    from lbf.features.config import FeatureConfig
    from lbf.filter.config import FilterConfig

    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ModelError(f"{where}: not an lbf model (metadata lacks {', '.join(missing)}); export one with `lbf export`")
    if meta[KEY_FORMAT] != FORMAT:
        raise ModelError(f"{where}: model format {meta[KEY_FORMAT]!r}, this code reads {FORMAT!r}")
    try:
        features = tuple(json.loads(meta[KEY_FEATURES]))
        theta = tuple(json.loads(meta[KEY_THETA]))
        fdict = json.loads(meta[KEY_FILTER])
        opset = int(meta[KEY_OPSET])
    except (ValueError, TypeError) as exc:
        raise ModelError(f"{where}: malformed lbf metadata ({exc})") from None
    try:
        config = config_from_dict(FilterConfig, fdict)
    except (ValueError, TypeError) as exc:
        raise ModelError(f"{where}: filter config in the model does not match this code ({exc})") from None
    want = config.theta_names
    if len(theta) != config.num_theta or theta != want:
        raise ModelError(f"{where}: model predicts {len(theta)} filter parameters {list(theta)}, "
                         f"the {config.variant!r} filter needs {config.num_theta} {list(want)}")
    try:
        fc = config_from_dict(FeatureConfig, json.loads(meta.get(KEY_FEATURE_CONFIG, "{}")))
    except (ValueError, TypeError) as exc:
        raise ModelError(f"{where}: feature config in the model does not match this code ({exc})") from None
    if features != fc.feature_names:
        raise ModelError(f"{where}: model was trained on a different secondary-feature list "
                         f"({first_difference(features, fc.feature_names)})")
    return ModelInfo(where, features, theta, config, meta[KEY_TRAIN_DIGEST], meta[KEY_VERSION], opset, dict(meta),
                     fc)


class ThetaModel:
    """An exported LBF network run by onnxruntime on the CPU.

    ``threads``: onnxruntime intra-op threads (None: its default, all cores).
    """

    def __init__(self, path: str | os.PathLike, threads: int | None = None) -> None:
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"{path}: no such model file")
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        opts.log_severity_level = 3  # keep onnxruntime's warnings off the user's terminal
        # no busy-waiting workers between runs: the numba filter runs right after each tile's network on
        # the same cores, and spinning onnxruntime threads would take CPU from it
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self._session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types for unreadable/invalid files
            raise ModelError(f"{path}: not a readable ONNX model ({one_line(exc)})") from None
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        self.info = parse_metadata(meta, str(path))
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if [i.name for i in inputs] != [INPUT_NAME] or [o.name for o in outputs] != [OUTPUT_NAME]:
            raise ModelError(f"{path}: graph has inputs {[i.name for i in inputs]} and outputs "
                             f"{[o.name for o in outputs]}, expected ['{INPUT_NAME}'] and ['{OUTPUT_NAME}']")
        n_in = inputs[0].shape[1] if len(inputs[0].shape) == 4 else None
        n_out = outputs[0].shape[1] if len(outputs[0].shape) == 4 else None
        if n_in != len(self.info.feature_names):
            raise ModelError(f"{path}: graph input has shape {inputs[0].shape}, expected "
                             f"(1, {len(self.info.feature_names)}, H, W)")
        if isinstance(n_out, int) and n_out != len(self.info.theta_names):
            raise ModelError(f"{path}: graph outputs {n_out} parameters, metadata names {len(self.info.theta_names)}")
        self.path = path

    @property
    def filter_config(self) -> Any:
        """The lbf.filter.config.FilterConfig the network was trained with."""
        return self.info.filter_config

    @property
    def feature_config(self) -> Any:
        """The lbf.features.config.FeatureConfig of the preprocessing the network was trained on."""
        return self.info.feature_config

    @property
    def num_theta(self) -> int:
        return len(self.info.theta_names)

    def predict(self, secondary: np.ndarray, max_pixels: int = 1 << 14) -> np.ndarray:
        """(H, W, F) float32 raw secondary features (F = len(info.feature_names)) -> (H, W, K) float32 theta (>= 0).

        Runs in row bands of about ``max_pixels`` pixels (the MLP is per pixel, so
        banding is exact) to bound onnxruntime's working memory; rows are padded
        to a multiple of COLUMN_ALIGN (see there). Small bands are faster too: at 720p
        one 1M-pixel band made onnxruntime's arena grow by ~420 MB of fresh pages on the
        first call (0.58 s), 16k-pixel bands reuse ~20 MB (0.11 s; docs/benchmarks.md).
        """
        nf = len(self.info.feature_names)
        if secondary.ndim != 3 or secondary.shape[2] != nf:
            raise ValueError(f"secondary features have shape {secondary.shape}, expected (H, W, {nf})")
        h, w = secondary.shape[:2]
        wp = -(-w // COLUMN_ALIGN) * COLUMN_ALIGN
        out = np.empty((h, w, self.num_theta), np.float32)
        rows = max(1, max_pixels // wp)
        for y0 in range(0, h, rows):
            band = secondary[y0:y0 + rows]
            x = np.zeros((1, band.shape[2], band.shape[0], wp), np.float32)
            x[0, :, :, :w] = band.transpose(2, 0, 1)
            (theta,) = self._session.run([OUTPUT_NAME], {INPUT_NAME: x})
            out[y0:y0 + band.shape[0]] = theta[0, :, :, :w].transpose(1, 2, 0)
        return out
