"""``lbf train``: train the LBF network end to end through the filter (CPU)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lbf.errors import require, run_cli
from lbf.config import add_config_arguments, config_from_args, load_config
from lbf.train.config import TrainConfig, with_preset


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lbf train",
        description="Train the LBF per-pixel MLP through the differentiable cross-bilateral filter on a dataset "
                    "made by 'lbf datagen'. The run folder (--out) is the unit of work: config.json, checkpoints/, "
                    "metrics.csv and loss.png live there, and rerunning the same command resumes it.",
    )
    p.add_argument("--config", type=Path, help="JSON file with TrainConfig fields; flags given override it")
    add_config_arguments(p, TrainConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``lbf train``; a user's error (LbfError, OSError) propagates to lbf.errors.run_cli (one line, exit 2)."""
    args = build_parser().parse_args(argv)
    base = load_config(args.config, TrainConfig) if args.config else None
    if getattr(args, "preset", None) is not None:  # the preset's fields first; flags given with it override them
        base = with_preset(base or TrainConfig(), args.preset)
    cfg = config_from_args(TrainConfig, args, base)
    require("torch", "lbf train")
    from lbf.train.loop import train

    from lbf.train import distributed

    try:
        summary = train(cfg)
    finally:
        distributed.shutdown()  # the process group of a torchrun launch, if any
    if int(summary.get("rank", 0)) != 0:
        return 0  # rank 0 alone prints the summary
    print(json.dumps({k: summary[k] for k in ("run", "epochs", "best_val_relmse")}))
    print(f"best checkpoint: {Path(cfg.out) / 'checkpoints' / 'best.pt'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli("lbf train", main, None))
