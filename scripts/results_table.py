#!/usr/bin/env python3
"""Markdown tables from an evaluation's results.csv: mean relMSE and SSIM per method and spp, per-family wins.

Usage: python scripts/results_table.py REPORT/results.csv [--vs lbf]
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import defaultdict


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("csv")
    p.add_argument("--vs", default="lbf", help="method whose per-family wins/losses are listed")
    args = p.parse_args(argv)
    rows = [r for r in csv.DictReader(open(args.csv)) if r["status"] == "ok"]
    rel_col = next(c for c in rows[0] if c.startswith("relmse"))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    spps = sorted({int(r["spp"]) for r in rows})
    by = defaultdict(list)
    for r in rows:
        by[(r["method"], int(r["spp"]))].append(r)

    def mean(rs, col):
        vals = [float(r[col]) for r in rs if r[col] not in ("", "nan")]
        return sum(vals) / len(vals) if vals else math.nan

    for title, col, fmt in (("mean relMSE (eps 0.01)", rel_col, "{:.4f}"), ("mean SSIM (tonemapped)", "ssim_tonemapped", "{:.3f}"),
                            ("mean time (s)", "time_s", "{:.2f}")):
        print(f"\n{title}, scenes per cell in brackets\n")
        print("| method | " + " | ".join(f"{s} spp" for s in spps) + " |")
        print("|---|" + "---|" * len(spps))
        for m in methods:
            cells = []
            for s in spps:
                rs = by.get((m, s), [])
                cells.append(f"{fmt.format(mean(rs, col))} ({len(rs)})" if rs else "–")
            print(f"| {m} | " + " | ".join(cells) + " |")
    if args.vs in methods:
        print(f"\nper (scene, spp): methods with lower relMSE than {args.vs}\n")
        lbf_rows = {(r["scene"], int(r["spp"])): r for r in rows if r["method"] == args.vs}
        losses = defaultdict(list)
        for r in rows:
            key = (r["scene"], int(r["spp"]))
            if r["method"] in (args.vs, "noisy", "equal_time") or key not in lbf_rows:
                continue
            if float(r[rel_col]) < float(lbf_rows[key][rel_col]):
                losses[r["method"]].append(f"{r['family']}@{key[1]}")
        for m in methods:
            if m in losses:
                print(f"- {m} beats {args.vs} on {len(losses[m])}: {', '.join(losses[m])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
