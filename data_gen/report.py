"""How far a dataset's references converged, per family: ``python -m lbf.datagen.report DATA [DATA ...]``.

Reads only the manifest (``reference`` entries written by ``lbf datagen``; older
manifests without them are measured from the reference files) and prints a
Markdown table: scenes, spp reached (min / mean / max), mean and max over scenes of
the per-pixel relative standard error's mean over pixels, the worst pixel, the share of
scenes that met the target, and the reference render time per scene.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from typing import Any

import numpy as np

from lbf.dataset import Manifest, load_manifest


def _info(entry: Any) -> dict[str, Any]:
    if entry.reference:
        return entry.reference
    from lbf import exr
    from lbf.stats import error_summary, relative_std_error

    ref = exr.read_reference(entry.reference_path)
    e = error_summary(relative_std_error(ref.mean, ref.var))
    return {"spp": ref.spp, "rel_error_mean": e["mean"], "rel_error_p95": e["p95"], "rel_error_max": e["max"]}


def family_rows(manifest: Manifest) -> list[dict[str, Any]]:
    """One dict per family (in first-seen order) plus an ``all`` row; numbers as plain floats."""
    groups: dict[str, list[tuple[dict[str, Any], float]]] = defaultdict(list)
    for s in manifest.scenes:
        groups[s.family].append((_info(s), float(s.timings.get("reference", float("nan")))))
    groups["all"] = [x for k in list(groups) for x in groups[k]]
    rows = []
    for fam, items in groups.items():
        spp = np.array([i["spp"] for i, _ in items], np.float64)
        mean = np.array([i["rel_error_mean"] for i, _ in items], np.float64)
        worst = np.array([i["rel_error_max"] for i, _ in items], np.float64)
        reached = [i.get("reached") for i, _ in items]
        rows.append({"family": fam, "scenes": len(items), "spp_min": spp.min(), "spp_mean": spp.mean(),
                     "spp_max": spp.max(), "err_mean": mean.mean(), "err_mean_worst": mean.max(),
                     "err_pixel_max": worst.max(),
                     "reached": (sum(bool(r) for r in reached), len(reached)) if None not in reached else None,
                     "seconds": float(np.mean([t for _, t in items]))})
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| family | scenes | spp reached min / mean / max | rel. std error, mean over scenes | worst scene "
             "| worst pixel | met target | reference s / scene |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        met = f"{r['reached'][0]}/{r['reached'][1]}" if r["reached"] else "—"
        lines.append(f"| {r['family']} | {r['scenes']} | {r['spp_min']:.0f} / {r['spp_mean']:.0f} / {r['spp_max']:.0f} "
                     f"| {100 * r['err_mean']:.2f} % | {100 * r['err_mean_worst']:.2f} % | "
                     f"{100 * r['err_pixel_max']:.0f} % | {met} | {r['seconds']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lbf.datagen.report", description=__doc__.splitlines()[0])
    p.add_argument("data", nargs="+", help="dataset folders made by 'lbf datagen'")
    args = p.parse_args(argv)
    for d in args.data:
        m = load_manifest(d)
        print(f"{d}: {len(m.scenes)}/{m.extra.get('planned_scenes', '?')} scenes")
        print(markdown(family_rows(m)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
