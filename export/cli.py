"""``lbf export``: turn a training run's checkpoint into an ONNX model for `lbf denoise`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lbf.errors import require, run_cli

PROG = "lbf export"
DESCRIPTION = """\
Export the LBF network of a training run to ONNX. The graph maps raw secondary
features (1, F, H, W) (F = 36; 42 with --color-features) to theta (1, K, H, W), dynamic H, W;
the feature standardisation is folded into the first layer and the model's
metadata records the feature list, theta names, filter config, a sha256 of the
training config and the project version, so `lbf denoise --model` can refuse a
mismatched model. After writing, the export is checked: onnxruntime against torch
on random inputs (max relative error must stay below --tolerance).
Exit codes: 0 done, 2 bad input (missing/unreadable checkpoint, feature list that
differs from this code, existing output without --force, failed check).
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN", help="training run folder (RUN/checkpoints/*.pt) or a checkpoint file")
    p.add_argument("--out", required=True, metavar="MODEL.onnx", help="ONNX file to write")
    p.add_argument("--checkpoint", default="best", metavar="best|last|PATH",
                   help="which checkpoint of RUN: best (lowest validation relMSE), last, or a path (default: best)")
    p.add_argument("--opset", type=int, default=None, metavar="N", help="ONNX opset (default: 17; onnxruntime runs <= 28)")
    p.add_argument("--tolerance", type=float, default=1e-5,
                   help="max relative error allowed between onnxruntime and torch in the check (default: 1e-5)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``lbf export``; a user's error (LbfError, OSError) propagates to lbf.errors.run_cli (one line, exit 2)."""
    args = build_parser().parse_args(argv)
    require("torch", "lbf export")
    require("onnx", "lbf export")
    from lbf.export.onnx_export import (DEFAULT_OPSET, ExportError, checkpoint_path, export_checkpoint,
                                        validate_checkpoint, verify_export)
    from lbf.train.checkpoint import load_checkpoint
    from lbf.fsutil import check_outputs

    out = Path(args.out)
    opset = DEFAULT_OPSET if args.opset is None else args.opset
    check_outputs([("--out", out, (".onnx",))], [args.run], args.force)  # not the checkpoint, --force, .onnx
    if not 7 <= opset <= 28:
        raise ExportError(f"--opset {opset}: must be in 7..28 (onnxruntime's range)")
    if not Path(args.run).exists():
        raise ExportError(f"{args.run}: no such run folder or checkpoint")
    path = checkpoint_path(args.run, args.checkpoint)
    ckpt = load_checkpoint(path)
    net, _ = validate_checkpoint(ckpt, str(path))
    meta = export_checkpoint(ckpt, out, opset=opset, where=str(path))
    err = verify_export(net, out)
    if not err <= args.tolerance:
        out.unlink(missing_ok=True)
        raise ExportError(f"{out}: onnxruntime differs from torch by {err:.3g} relative (> {args.tolerance:g}); removed")
    print(f"{path} -> {out} (opset {opset}, {len(meta)} metadata keys, filter {meta['lbf.filter_config']}); "
          f"onnxruntime vs torch max relative error {err:.2e}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(PROG, main, None))
