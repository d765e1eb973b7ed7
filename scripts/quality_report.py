#!/usr/bin/env python3
"""Regenerate the quality tables and images of the docs (issue 12) with one command.

Runs `lbf evaluate` over a held-out set with every method at every spp level (plus --models NAME=PATH
ablation rows; --oracle adds the oracle-θ ceiling, slow), writes OUT/quality.md (per-spp markdown tables of
relMSE, PSNR and SSIM per scene and the geometric mean of ratios to OIDN) and OUT/images/; --docs also
refreshes the marked block of docs/benchmarks.md and docs/images/eval/. Reruns resume (lbf evaluate's cache).

    nice -n 15 .venv/bin/python scripts/quality_report.py --data data/heldout --out out/quality \\
        [--models no-vs=a.onnx ...] [--oracle] [--docs]

Options: lbf.evaluate.quality.QualityConfig (--help).
"""
from __future__ import annotations

import argparse
import shlex
import sys


def main(argv: list[str] | None = None) -> int:
    from lbf.config import add_config_arguments, config_from_args
    from lbf.evaluate.quality import QualityConfig, run_quality_report

    p = argparse.ArgumentParser(prog="quality_report.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, QualityConfig)
    given = sys.argv[1:] if argv is None else list(argv)
    cfg = config_from_args(QualityConfig, p.parse_args(given))
    command = "python scripts/quality_report.py " + " ".join(shlex.quote(a) for a in given)
    md = run_quality_report(cfg, command=command, log=lambda m: print(m, file=sys.stderr))
    print(f"tables: {md}")
    return 0


if __name__ == "__main__":
    from lbf.errors import run_cli

    sys.exit(run_cli("quality_report", main, None))
