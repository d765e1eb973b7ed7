"""lbf-select's work after the filter at 1280×720: the five candidates' SURE estimates, the selector's
descriptors, its MLP and the blend, timed stage by stage on random candidates (the stages' cost does not depend
on the values).

The estimates run through ``lbf.filter.selection.sure_errors`` (one pass for all candidates) when the code has
it, else through one ``sure_error`` call per candidate (the code before it), so the same script times an older
checkout put first on PYTHONPATH: ``PYTHONPATH=OLD_CHECKOUT python bench/bench_selection.py``. Kernels are
compiled (or loaded) by an untimed first round; then --repeats rounds, each stage's minimum and median printed.

Usage: python bench/bench_selection.py [--size 1280x720] [--repeats 5] [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT (default 1280x720)")
    p.add_argument("--repeats", type=int, default=5, help="timed rounds (default 5)")
    p.add_argument("--json", help="also write the results to this JSON file")
    args = p.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))

    import lbf
    import lbf.filter.selection as selection
    from lbf.filter.selector import load_selector, selector_features, selector_path_for
    from lbf.inference.method import default_model_path

    selector = load_selector(selector_path_for(default_model_path()))
    k = len(selector.scales)
    rng = np.random.default_rng(0)
    outputs = rng.gamma(2.0, 0.3, (k, h, w, 3)).astype(np.float32)
    color = (outputs[0] * rng.uniform(0.5, 1.5, (h, w, 3))).astype(np.float32)
    color_var = rng.uniform(1e-4, 0.05, (h, w, 3)).astype(np.float32)
    inverse_weights = rng.uniform(0.005, 1.0, (k, h, w)).astype(np.float32)
    one_pass = hasattr(selection, "sure_errors")

    def estimates() -> np.ndarray:
        if one_pass:
            return selection.sure_errors(outputs, color, color_var, inverse_weights)
        return np.stack([selection.sure_error(outputs[j], color, color_var, inverse_weights[j], outputs[0])
                         for j in range(k)])

    times: dict[str, list[float]] = {"estimates": [], "descriptors": [], "mlp": [], "blend": [], "total": []}
    for rnd in range(args.repeats + 1):
        t = {}
        s = time.perf_counter()
        errors = estimates()
        t["estimates"] = time.perf_counter() - s
        s = time.perf_counter()
        feats, base = selector_features(outputs, errors, inverse_weights, color_var, 8.0, selector.radii,
                                        selector.soft_radius, selector.tau)
        t["descriptors"] = time.perf_counter() - s
        s = time.perf_counter()
        weights = selector.weights(feats, base)
        t["mlp"] = time.perf_counter() - s
        s = time.perf_counter()
        blended = np.zeros(outputs.shape[1:], np.float32)
        for j in range(k):
            blended += weights[j][..., None] * outputs[j]
        t["blend"] = time.perf_counter() - s
        t["total"] = sum(t.values())
        if rnd:  # round 0 compiles or loads the kernels
            for name, v in t.items():
                times[name].append(v)
    result = {"lbf": lbf.__file__, "size": [w, h], "candidates": k, "one_pass_estimates": one_pass,
              "repeats": args.repeats,
              "seconds": {n: {"min": min(v), "median": float(np.median(v))} for n, v in times.items()}}
    print(f"{args.size}, {k} candidates, estimates {'in one pass' if one_pass else 'per candidate'} ({lbf.__file__})")
    for n, v in result["seconds"].items():
        print(f"  {n:12s} min {v['min']:.3f} s  median {v['median']:.3f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
