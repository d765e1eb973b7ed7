"""``lbf evaluate --sampling``: sampling strategies compared at equal budget and at equal time.

1. lbf.datagen.sampling_set renders every scene (``--xml`` files or a ``--data`` set's scenes)
   with each strategy at every mean budget (``--spp``) into ``OUT/inputs`` (one dataset entry
   ``<scene>~<strategy>``), timing render + intermediate reconstructions, and renders uniform
   buffers at the equal-time counts (``<scene>~uniform`` at higher levels);
2. the ordinary evaluation (lbf.evaluate.runner) denoises every entry and level with every
   ``--methods`` denoiser into ``OUT/results.csv`` and ``OUT/outputs/``;
3. ``sampling_rows`` pairs the rows: per (scene, budget, strategy, denoiser) the relMSE, the
   uniform relMSE at the same budget, the strategy's time and the uniform relMSE at equal time;
   written to ``OUT/sampling.csv`` and summarised in report.html (``sampling_section``) with the
   sampling maps beside the denoised images.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lbf.config import save_config
from lbf.evaluate.config import DEFAULT_METHODS, SAMPLING_METHODS, EvaluateConfig
from lbf.evaluate.runner import Evaluation, output_path, run_evaluation
from lbf.fsutil import check_result_folder, write_text_atomic

INPUTS_DIR = "inputs"
SAMPLING_CSV = "sampling.csv"
SAMPLING_CONFIG = "sampling_config.json"
SEP, UNIFORM = "~", "uniform"
COLUMNS = ("scene", "budget", "strategy", "denoiser", "relmse", "uniform_relmse", "ratio_equal_budget",
           "time_s", "render_s", "estimate_s", "uniform_time_s", "equal_time_spp", "equal_time_relmse",
           "ratio_equal_time")


def sampling_methods(cfg: EvaluateConfig) -> tuple[str, ...]:
    """The denoisers of a sampling comparison: --methods, or lbf sure oidn when it was not given."""
    return SAMPLING_METHODS if tuple(cfg.methods) == DEFAULT_METHODS else tuple(cfg.methods)


def run_sampling_evaluation(cfg: EvaluateConfig, log: Callable[[str], None] | None = None) -> Evaluation:
    """Render the inputs (kept when complete), evaluate them, write OUT/sampling.csv; the Evaluation."""
    from lbf.datagen.sampling_set import build_sampling_dataset, dataset_scenes, entry_id, xml_scenes

    say = log or (lambda m: None)
    out = Path(cfg.out)
    check_result_folder("--out", out)
    out.mkdir(parents=True, exist_ok=True)
    save_config(out / SAMPLING_CONFIG, cfg)
    scenes = xml_scenes(cfg.xml, cfg.res) if cfg.xml else dataset_scenes(cfg.data, cfg.scenes)
    if not scenes:
        from lbf.evaluate.runner import EvaluateError

        raise EvaluateError("--sampling: no scenes to render")
    manifest = build_sampling_dataset(out / INPUTS_DIR, scenes, tuple(cfg.sampling), tuple(cfg.spp),
                                      initial_spp=cfg.initial_spp, iterations=cfg.iterations, ref_spp=cfg.ref_spp,
                                      seed=cfg.render_seed, log=say)
    strategies = manifest.extra["sampling"]["settings"]["strategies"]
    ids = tuple(entry_id(s.id, st) for s in scenes for st in strategies)
    levels = tuple(sorted({lv for e in manifest.scenes if e.id in ids for lv in e.spp}))
    inner = replace(cfg, data=str(out / INPUTS_DIR), xml=None, res=None, scenes=ids, spp=levels,
                    methods=sampling_methods(cfg), equal_time=False,
                    compare_spp=cfg.compare_spp or tuple(cfg.spp))

    def quiet(msg: str) -> None:  # adaptive entries have no equal-time levels: expected, not a warning
        if "no buffers at spp" not in msg:
            say(msg)

    ev = run_evaluation(inner, log=quiet if log else None)
    write_text_atomic(out / SAMPLING_CSV, _csv(sampling_rows(ev)))
    return ev


def _geo(values: list[float]) -> float:
    v = [x for x in values if x > 0 and math.isfinite(x)]
    return math.exp(float(np.mean(np.log(v)))) if v else math.nan


def sampling_rows(ev: Evaluation) -> list[dict[str, Any]]:
    """Per (scene, budget, strategy, denoiser): relMSE at equal budget and against uniform at equal time."""
    info = ev.manifest.extra.get("sampling")
    if not info:
        return []
    by = {(r.scene, r.spp, r.method): r for r in ev.rows if r.ok}
    wanted = {r.scene for r in ev.rows}
    out = []
    for scene_id, sc in info["scenes"].items():
        if f"{scene_id}{SEP}{UNIFORM}" not in wanted:
            continue
        for b, per in sc["budgets"].items():
            budget = int(b)
            for strategy in info["settings"]["strategies"]:
                t = per.get(strategy)
                if t is None:
                    continue
                n = int(t["equal_time_spp"])
                for d in ev.config.methods:
                    row = by.get((f"{scene_id}{SEP}{strategy}", budget, d))
                    uni = by.get((f"{scene_id}{SEP}{UNIFORM}", budget, d))
                    eqt = by.get((f"{scene_id}{SEP}{UNIFORM}", n, d))
                    rel = row.relmse if row else math.nan
                    out.append({
                        "scene": scene_id, "budget": budget, "strategy": strategy, "denoiser": d, "relmse": rel,
                        "uniform_relmse": uni.relmse if uni else math.nan,
                        "ratio_equal_budget": rel / uni.relmse if uni and uni.relmse > 0 else math.nan,
                        "time_s": float(t["time_s"]), "render_s": float(t["render_s"]),
                        "estimate_s": float(t["estimate_s"]), "uniform_time_s": float(per[UNIFORM]["time_s"]),
                        "equal_time_spp": n, "equal_time_relmse": eqt.relmse if eqt else math.nan,
                        "ratio_equal_time": rel / eqt.relmse if eqt and eqt.relmse > 0 else math.nan})
    return out


def summary_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (budget, strategy, denoiser): means over scenes, geometric means of the ratios."""
    keys = list(dict.fromkeys((r["budget"], r["strategy"], r["denoiser"]) for r in rows))
    out = []
    for budget, strategy, d in keys:
        sel = [r for r in rows if (r["budget"], r["strategy"], r["denoiser"]) == (budget, strategy, d)]
        out.append({"budget": budget, "strategy": strategy, "denoiser": d, "scenes": len(sel),
                    "relmse": float(np.mean([r["relmse"] for r in sel])),
                    "ratio_equal_budget": _geo([r["ratio_equal_budget"] for r in sel]),
                    "time_s": float(np.mean([r["time_s"] for r in sel])),
                    "estimate_s": float(np.mean([r["estimate_s"] for r in sel])),
                    "equal_time_spp": float(np.mean([r["equal_time_spp"] for r in sel])),
                    "equal_time_relmse": float(np.mean([r["equal_time_relmse"] for r in sel])),
                    "ratio_equal_time": _geo([r["ratio_equal_time"] for r in sel])})
    return out


def _csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _num(v: float, fmt: str = ".4g") -> str:
    return "–" if v is None or not math.isfinite(v) else format(v, fmt)


def sampling_section(ev: Evaluation) -> str:
    """The report's sampling section: the strategy x denoiser table and, per scene and budget, the
    sampling maps beside the denoised images ('' when the dataset is not a sampling comparison)."""
    from lbf.evaluate.report import _e

    rows = sampling_rows(ev)
    if not rows:
        return ""
    head = ("<tr><th>budget (mean spp)</th><th>strategy</th><th>denoiser</th><th>scenes</th>"
            "<th>relMSE, equal budget (mean)</th><th>× uniform, equal budget</th>"
            "<th>time [s]: render + estimates</th><th>of which estimates</th><th>uniform spp at equal time</th>"
            "<th>uniform relMSE at equal time</th><th>× uniform, equal time</th></tr>")
    body = "".join(
        f"<tr><td>{s['budget']}</td><td>{_e(s['strategy'])}</td><td>{_e(s['denoiser'])}</td><td>{s['scenes']}</td>"
        f"<td>{_num(s['relmse'])}</td><td>{_num(s['ratio_equal_budget'], '.3f')}</td><td>{_num(s['time_s'], '.3g')}</td>"
        f"<td>{_num(s['estimate_s'], '.3g')}</td><td>{_num(s['equal_time_spp'], '.3g')}</td>"
        f"<td>{_num(s['equal_time_relmse'])}</td><td>{_num(s['ratio_equal_time'], '.3f')}</td></tr>"
        for s in summary_rows(rows))
    settings = ev.manifest.extra["sampling"]["settings"]
    intro = (f"<h2 id='sampling'>Sampling strategies</h2><p>Every strategy renders the same scene with the same seed "
             f"at the same mean budget (adaptive: {settings['initial_spp']} spp uniform first, "
             f"{settings['iterations']} round(s)); each result is denoised by every method. "
             "<b>Equal budget</b>: relMSE against the uniform render at that mean spp with the same denoiser "
             "(geometric mean of per-scene ratios). <b>Equal time</b>: the strategy's render time plus its "
             "intermediate reconstructions and estimates buys the uniform render more samples (seconds per "
             "sample from the uniform render at the budget, rounded down to even); the ratio is against that "
             "uniform render with the same denoiser. Per-scene numbers: <code>sampling.csv</code>.</p>")
    table = f"<table class='results sampling'><thead>{head}</thead><tbody>{body}</tbody></table>"
    return intro + table + _galleries(ev, rows)


def _galleries(ev: Evaluation, rows: list[dict[str, Any]]) -> str:
    """Per (scene, budget): one line per strategy: its sampling map, then each denoiser's output."""
    from lbf.buffers import BufferError
    from lbf.evaluate import figures
    from lbf.evaluate.report import _b64, _e
    from lbf.exr import read_buffers, read_reference, read_rgb
    from lbf.metrics import crop_border
    from lbf.sampling import sample_map_rgb

    border = ev.config.border
    parts = []
    for scene_id, budget in dict.fromkeys((r["scene"], r["budget"]) for r in rows):
        sel = [r for r in rows if r["scene"] == scene_id and r["budget"] == budget]
        strategies = list(dict.fromkeys(r["strategy"] for r in sel))
        denoisers = list(dict.fromkeys(r["denoiser"] for r in sel))
        try:
            uni = ev.manifest.scene(f"{scene_id}{SEP}{UNIFORM}")
            ref = crop_border(read_reference(uni.reference_path).mean, border)
            maps = {s: crop_border(read_buffers(ev.manifest.scene(f"{scene_id}{SEP}{s}").buffer_path(budget))
                                   .pixel_spp[..., None], border)[..., 0] for s in strategies}
        except (BufferError, KeyError) as exc:
            parts.append(f"<p class='failures'>{_e(scene_id)} @ {budget} spp: cannot show images ({_e(exc)})</p>")
            continue
        top = max(float(m.max()) for m in maps.values())

        def cell(img_png: bytes, caption: str, alt: str) -> str:
            return (f"<figure class='sampcell'><img alt='{_e(alt)}' src='{_b64(img_png)}'>"
                    f"<figcaption>{_e(caption)}</figcaption></figure>")

        lines = [f"<div class='samprow'>{cell(figures.image_png(ref), 'reference', 'reference')}</div>"]
        for s in strategies:
            m = maps[s]
            cells = [cell(figures.png_bytes(sample_map_rgb(m, top)),
                          f"{s}: {int(m.min())}–{int(m.max())} spp, mean {float(m.mean()):.3g}", f"sampling map {s}")]
            for d in denoisers:
                r = next(x for x in sel if x["strategy"] == s and x["denoiser"] == d)
                try:
                    img = crop_border(read_rgb(output_path(ev.out_dir, f"{scene_id}{SEP}{s}", budget, d)), border)
                except BufferError:
                    continue
                cells.append(cell(figures.image_png(img), f"{s} + {d}: relMSE {_num(r['relmse'])}", f"{s} {d}"))
            lines.append(f"<div class='samprow' data-strategy='{_e(s)}'>{''.join(cells)}</div>")
        parts.append(f"<section class='sampling-gallery'><h3>{_e(scene_id)} @ {budget} spp (mean)</h3>"
                     f"<p>Sampling maps share one colour scale: dark blue = fewest, yellow = {int(top)} samples "
                     f"per pixel.</p>{''.join(lines)}</section>")
    return "".join(parts)


SAMPLING_CSS = (".samprow{display:flex;flex-wrap:wrap;gap:.4em;margin:.3em 0}"
                ".sampcell{margin:0;font-size:12px}.sampcell img{width:160px;image-rendering:pixelated;display:block}")
