"""``lbf evaluate``: compare denoisers on a test set; write results.csv, report.html and figures/."""
from __future__ import annotations

import argparse
import sys

from lbf.config import add_config_arguments, config_from_args
from lbf.errors import UsageError
from lbf.evaluate.config import EvaluateConfig

DESCRIPTION = """\
Run every method on every scene and spp level of a dataset (same inputs, same
border crop) and write, under --out:
  config.json   the options of this run
  results.csv   one row per (scene, family, spp, method): relMSE (eps 0.01),
                PSNR and SSIM (tonemapped), wall time, status (ok/failed/skipped)
  outputs/      every output image (EXR), used to resume an interrupted run
  figures/      error-vs-spp and quality-vs-time plots (PNG)
  report.html   self-contained page: tables, plots, image comparisons
Rerunning with the same --out computes only the missing rows. A method that
cannot be imported or raises is recorded as failed rows, not dropped.
The 'equal_time' row is the noisy input at the spp level that the peer
method's (default lbf) time would buy, from the manifest's render timings.
With --sampling STRATEGY..., the scenes of --xml (or of --data) are first
rendered with every sampling strategy at every --spp mean budget (plus uniform
renders at equal time) into OUT/inputs, then evaluated; sampling.csv and the
report's "Sampling strategies" section compare them (docs/adaptive.md).
See docs/evaluation.md."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lbf evaluate", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, EvaluateConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(EvaluateConfig, args)  # EvaluateConfigError: one line via lbf.errors.run_cli
    from lbf.evaluate.report import build_report
    from lbf.evaluate.runner import run_evaluation
    from lbf.methods import METHODS

    unknown = [m for m in cfg.methods if m not in METHODS]
    if unknown:
        raise UsageError(f"unknown method {', '.join(unknown)}; known: {', '.join(METHODS)}")

    def log(msg: str) -> None:
        print(f"lbf evaluate: {msg}", file=sys.stderr)

    if cfg.sampling:
        from lbf.evaluate.sampling import run_sampling_evaluation

        ev = run_sampling_evaluation(cfg, log=log)
    else:
        ev = run_evaluation(cfg, log=log)  # EvaluateError, DatasetError, DiskFullError: one line, exit 2
    page = build_report(ev)
    failed = sorted({r.method for r in ev.rows if r.status == "failed"})
    print(f"{len(ev.rows)} rows ({ev.ran} computed, {ev.kept} kept from before) -> {ev.out_dir / 'results.csv'}")
    print(f"report: {page}")
    if failed:
        print(f"failed rows for: {', '.join(failed)} (see the report's Failures section)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
