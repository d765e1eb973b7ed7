#!/usr/bin/env python3
"""Install a trained run as the built-in default model: lbf/models/default.onnx + default.json.

default.json records where the model came from (run, dataset, command, validation metrics) and a numerical
fingerprint of the feature code it was trained with (the secondary features of a fixed synthetic input), so
tests/test_shipped_model.py fails if the feature extraction changes without retraining the model.

``--set-color-distance MODE`` (or ``--set-filter FIELD=VALUE`` for any FilterConfig field) changes the
installed model's filter instead (no run, no retraining): the bilateral colour term's distance in the ONNX
metadata and default.json, with the reason recorded under "changes". The model file's bytes change, so its
selector (default.selector.json, lbf train-selector) must be trained again. The network's weights stay as trained. Used when a filter change measured better with the shipped
θ on validation scenes (docs/benchmarks.md). With ``--models-dir DIR`` it rewrites DIR/default.onnx and
DIR/default.json (a copy to measure before installing) instead of the installed pair.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

from lbf.filter.config import COLOR_DISTANCES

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
    p.add_argument("run", type=Path, nargs="?", help="training run folder")
    p.add_argument("--command", help="the lbf train command that produced the run (recorded; needed with RUN)")
    p.add_argument("--set-color-distance", choices=COLOR_DISTANCES,
                   help="instead of installing a run: set the installed model's colour distance (FilterConfig)")
    p.add_argument("--set-filter", action="append", default=[], metavar="FIELD=VALUE",
                   help="instead of installing a run: set a FilterConfig field of the installed model (VALUE as "
                        "JSON, e.g. output_spike_albedo_check=true); repeatable")
    p.add_argument("--why", default="", help="with --set-color-distance / --set-filter: the reason, recorded in "
                                             "default.json")
    p.add_argument("--models-dir", type=Path, default=MODELS,
                   help="with --set-color-distance: the folder of default.onnx + default.json to rewrite "
                        "(default: the installed model's)")
    args = p.parse_args(argv)
    if args.set_color_distance or args.set_filter:
        if args.run is not None or not args.why:
            p.error("--set-color-distance / --set-filter take no RUN and need --why")
        import json

        changes = {"color_distance": args.set_color_distance} if args.set_color_distance else {}
        for item in args.set_filter:
            key, sep, value = item.partition("=")
            if not sep:
                p.error(f"--set-filter {item!r}: expected FIELD=VALUE")
            try:
                changes[key] = json.loads(value)
            except json.JSONDecodeError:
                p.error(f"--set-filter {item!r}: VALUE must be JSON (true, 3, \"text\")")
        return set_filter_fields(changes, args.why, args.models_dir)
    if args.run is None or not args.command:
        p.error("RUN and --command are required (or --set-color-distance)")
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


def set_color_distance(mode: str, why: str, models: Path = MODELS) -> int:
    """Rewrite the model's filter config (ONNX metadata + default.json in ``models``) with color_distance = mode."""
    return set_filter_fields({"color_distance": mode}, why, models)


def set_filter_fields(changes: dict, why: str, models: Path = MODELS) -> int:
    """Rewrite the model's filter config (ONNX metadata + default.json in ``models``) with ``changes``
    (FilterConfig field -> value), recording each change and ``why`` under "changes" in default.json."""
    import json

    import onnx

    from lbf.config import config_from_dict, config_to_dict
    from lbf.filter.config import FilterConfig
    from lbf.fsutil import write_json_atomic
    from lbf.inference.onnx_model import KEY_FILTER, canonical_json

    onnx_path, info_path = models / "default.onnx", models / "default.json"
    model = onnx.load(str(onnx_path))
    props = {p.key: p for p in model.metadata_props}
    before = config_from_dict(FilterConfig, json.loads(props[KEY_FILTER].value))
    after = config_to_dict(FilterConfig(**{**config_to_dict(before), **changes}))
    props[KEY_FILTER].value = canonical_json(after)
    tmp = onnx_path.with_suffix(".onnx.tmp")
    onnx.save(model, str(tmp))
    tmp.replace(onnx_path)
    info = json.loads(info_path.read_text())
    info["filter_config"] = after
    change = {k: [getattr(before, k), v] for k, v in changes.items()}
    info.setdefault("changes", []).append({**change, "why": why,
                                           "network": "unchanged (trained with the earlier filter config)"})
    write_json_atomic(info_path, info)
    for k, (old, new) in change.items():
        print(f"{onnx_path}: {k} {old} -> {new}")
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
