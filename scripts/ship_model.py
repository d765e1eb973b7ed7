#!/usr/bin/env python3
"""Install a trained run as the built-in default model: lbf/models/default.onnx + default.json.

default.json records where the model came from (run, dataset, command, validation metrics) and a numerical
fingerprint of the feature code it was trained with (the secondary features of a fixed synthetic input), so
tests/test_shipped_model.py fails if the feature extraction changes without retraining the model.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

MODELS = Path(__file__).resolve().parent.parent / "lbf" / "models"


def feature_fingerprint() -> list[float]:
    """Per-feature means (36,) of the secondary features of synthetic_buffers(48, 48, 8, seed=0)."""
    from lbf.features import prepare_inputs
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(48, 48, 8, seed=0)
    sec = prepare_inputs(bufs).secondary.astype(np.float64)
    return [float(v) for v in sec.reshape(-1, sec.shape[-1]).mean(0)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run", type=Path, help="training run folder")
    p.add_argument("--command", required=True, help="the lbf train command that produced the run (recorded)")
    args = p.parse_args(argv)
    MODELS.mkdir(parents=True, exist_ok=True)
    onnx_path = MODELS / "default.onnx"
    rc = subprocess.call([sys.executable, "-m", "lbf", "export", str(args.run), "--out", str(onnx_path), "--force"])
    if rc:
        return rc
    from lbf.fsutil import write_json_atomic
    from lbf.train.checkpoint import load_checkpoint

    ck = load_checkpoint(args.run / "checkpoints" / "best.pt")
    info = {"run": _portable(str(args.run)), "train_command": args.command, "epoch": ck["epoch"],
            "validation": ck["metrics"],
            "train_config": {k: _portable(v) for k, v in ck["train_config"].items()},
            "filter_config": ck["filter_config"], "feature_fingerprint": feature_fingerprint(),
            "fingerprint_input": "lbf.synthetic.synthetic_buffers(48, 48, 8, seed=0) -> prepare_inputs -> secondary.mean(0)"}
    write_json_atomic(MODELS / "default.json", info)
    print(f"installed {onnx_path} ({onnx_path.stat().st_size} bytes) and default.json")
    return 0


def _portable(value):
    """A path of the machine that trained the model becomes its last two parts (the file ships; the machine's
    folder layout means nothing elsewhere); other values pass through."""
    if isinstance(value, str) and Path(value).is_absolute():
        return str(Path(*Path(value).parts[-2:]))
    if isinstance(value, list):
        return [_portable(v) for v in value]
    return value


if __name__ == "__main__":
    sys.exit(main())
