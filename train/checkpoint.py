"""Training checkpoints: the one place that writes, reads and checks ``RUN/checkpoints/*.pt``.

A checkpoint is a plain dict that ``torch.load(weights_only=True)`` can read: tensors,
dicts with string keys, lists, tuples, str, int, float, bool and None only (no pickled
classes), so loading a file never runs code from it. Keys (format 2)::

    format               CHECKPOINT_FORMAT
    class, init_kwargs, state_dict      LBFNet.to_checkpoint()
    filter_config        FilterConfig as a dict
    feature_config       lbf.features.config.FeatureConfig as a dict (optional: the defaults when absent)
    feature_names        the secondary-feature names it was trained on (36, or 42 with colour features)
    theta_names          the filter parameters it predicts, in order
    train_config         TrainConfig as a dict; train_config_digest: config_digest of it, resumable fields left out
    lbf_version, epoch, best_val_relmse
    metrics              this epoch's metrics.csv row; metrics_history: every row up to this epoch
    training_state       optimiser state, torch and numpy RNG states (resuming needs them)

Format 1 (before the ``format`` key existed) had no ``metrics_history``: such files
export as before, and a run resumes from one with its rows read back from metrics.csv.
"""
from __future__ import annotations

import hashlib
import io
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

from lbf.errors import DiskFullError, LbfError, is_disk_full, one_line
from lbf.fsutil import atomic_path
from lbf.inference.onnx_model import canonical_json, first_difference

#: Written as ``format`` into every checkpoint.
CHECKPOINT_FORMAT = 2
#: Keys every exportable checkpoint has besides LBFNet.to_checkpoint()'s own.
REQUIRED_KEYS = ("filter_config", "feature_names", "train_config")
#: Keys a run needs to resume from a checkpoint (format 1 lacks metrics_history: its rows come from metrics.csv).
RESUME_KEYS = ("epoch", "best_val_relmse", "training_state")

_PLAIN = (str, int, float, bool, type(None))


class CheckpointError(LbfError, ValueError):
    """A checkpoint that cannot be read or used; the message names the file."""


def config_digest(config: dict[str, Any], ignore: tuple[str, ...] = ()) -> str:
    """sha256 (hex) of a config dict as canonical JSON, keys in ``ignore`` left out.

    The one digest of a training config: exported models carry it of the whole
    config, checkpoints of the config without its resumable fields.
    """
    kept = {k: v for k, v in config.items() if k not in ignore}
    return hashlib.sha256(canonical_json(kept).encode()).hexdigest()


def check_plain(obj: Any, where: str = "checkpoint") -> None:
    """Raise TypeError unless ``obj`` holds only what weights_only loading accepts (see module doc)."""
    import torch

    if isinstance(obj, (torch.Tensor, *_PLAIN)):
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} is a {type(k).__name__}")
            check_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(f"{where} is a {type(obj).__module__}.{type(obj).__name__}; checkpoints hold plain data only")


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and rename; a full disk raises DiskFullError(path).

    On any failure ``path`` keeps its previous content and no temporary file is left.
    """
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
    except OSError as exc:
        if is_disk_full(exc):
            raise DiskFullError(path) from exc
        raise


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write ``payload`` (plain data, see module doc) atomically; ``format`` is added."""
    import torch

    payload = {"format": CHECKPOINT_FORMAT, **payload}
    check_plain(payload)
    buf = io.BytesIO()
    torch.save(payload, buf)  # serialised in memory, so a full disk is an OSError naming the file
    write_bytes_atomic(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint onto the CPU with ``torch.load(weights_only=True)``.

    Raises CheckpointError naming ``path`` for a missing, truncated, corrupt or
    foreign file, or one of a newer format.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a truncated one lacks its directory
        raise CheckpointError(f"{path}: not a readable torch checkpoint (not a complete torch archive: truncated, "
                              f"corrupt or another kind of file)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(exc))
        what = f" ({found.group(1)})" if found else ""
        raise CheckpointError(f"{path}: holds pickled objects other than plain data{what}; refused "
                              f"(checkpoints are read with weights_only=True)") from None
    except (RuntimeError, EOFError, ValueError, zipfile.BadZipFile, KeyError, OSError) as exc:
        raise CheckpointError(f"{path}: not a readable torch checkpoint (corrupt? {one_line(exc)[:160]})") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: checkpoint is a {type(ckpt).__name__}, expected a dict")
    fmt = ckpt.get("format", 1)
    if not isinstance(fmt, int) or fmt > CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {fmt!r}, this code reads up to {CHECKPOINT_FORMAT}")
    return ckpt


def validate_checkpoint(ckpt: dict[str, Any], where: str = "checkpoint"):
    """Check a checkpoint against this code; return ``(LBFNet, FilterConfig)``. Raises CheckpointError."""
    from lbf.config import config_from_dict
    from lbf.filter.config import FilterConfig
    from lbf.model import LBFNet

    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{where}: lacks {', '.join(missing)} (not written by `lbf train`?)")
    names = tuple(ckpt["feature_names"])
    want = feature_config_of(ckpt, where).feature_names
    if names != want:
        raise CheckpointError(f"{where}: trained on a different secondary-feature list than this code has "
                              f"({first_difference(names, want)}); retrain or use matching code")
    try:
        config = config_from_dict(FilterConfig, dict(ckpt["filter_config"]))
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{where}: filter_config does not match this code ({exc})") from None
    try:
        net = LBFNet.from_checkpoint(ckpt)
    except (ValueError, TypeError, KeyError, RuntimeError) as exc:  # what a malformed state dict raises
        raise CheckpointError(f"{where}: cannot rebuild LBFNet ({type(exc).__name__}: {one_line(exc)})") from None
    k = net.output.out_features
    if k != config.num_theta:
        raise CheckpointError(f"{where}: network predicts {k} parameters, the {config.variant!r} filter needs "
                              f"{config.num_theta}")
    if "theta_names" in ckpt and tuple(ckpt["theta_names"]) != config.theta_names:
        raise CheckpointError(f"{where}: theta_names {list(ckpt['theta_names'])} differ from "
                              f"{list(config.theta_names)}")
    n_in = net.init_kwargs["n_inputs"]
    if n_in != len(want):
        raise CheckpointError(f"{where}: network takes {n_in} inputs, expected {len(want)}")
    return net, config


def feature_config_of(ckpt: dict[str, Any], where: str = "checkpoint"):
    """The checkpoint's lbf.features.config.FeatureConfig (the defaults for one written before it existed)."""
    from lbf.config import config_from_dict
    from lbf.features.config import FeatureConfig

    try:
        return config_from_dict(FeatureConfig, dict(ckpt.get("feature_config") or {}))
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{where}: feature_config does not match this code ({exc})") from None


def check_resumable(ckpt: dict[str, Any], where: str) -> None:
    """Raise CheckpointError unless ``ckpt`` carries what resuming a run needs."""
    missing = [k for k in RESUME_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{where}: cannot resume from it (checkpoint format {ckpt.get('format', 1)} lacks "
                              f"{', '.join(missing)}); export it, or train on with a new --out")


__all__ = ["CHECKPOINT_FORMAT", "CheckpointError", "config_digest", "save_checkpoint",
           "load_checkpoint", "validate_checkpoint", "check_resumable", "write_bytes_atomic"]
