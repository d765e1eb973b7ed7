"""The quality report of issue 12: every method on a held-out set, one markdown table per spp, the docs' images.

``run_quality_report(cfg)`` runs ``lbf evaluate`` (lbf.evaluate.runner) over ``cfg.data`` with every
method (and ``--models NAME=PATH`` ablation rows), optionally the oracle-θ ceiling
(``lbf.train.oracle``), then writes into ``cfg.out``:

- ``quality.md``: a summary table (geometric mean over scenes of each method's relMSE ratio to the
  peer, default OIDN, per spp) and per spp the relMSE, PSNR and SSIM of every scene;
- ``images/``: ``error_vs_spp.png``, ``quality_vs_time.png`` (from the evaluation's figures) and
  ``example_<spp>spp.png`` (rows: example scenes; columns: the methods' outputs and the reference);
- ``eval/``: the lbf evaluate report folder (results.csv, report.html, outputs/), resumable;
- ``oracle/``: the oracle's results.csv (with ``oracle``).

With ``docs`` the images are copied into ``docs_images`` and the block between
``<!-- quality-report:begin -->`` and ``<!-- quality-report:end -->`` of ``docs_file`` is replaced by
quality.md. The oracle is fitted and scored on a stride grid (lbf.train.oracle): its columns are
relMSE against the dataset's reference on that grid, and its ratio to the peer uses the peer's
score on the same grid.
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from lbf.errors import UsageError
from lbf.evaluate.results import OK, ResultRow

BEGIN_MARK = "<!-- quality-report:begin -->"
END_MARK = "<!-- quality-report:end -->"
#: Families whose first scene is an example row of the comparison image (when present).
EXAMPLE_FAMILIES = ("glass", "mixed", "hard_lights")
ORACLE_METHODS = ("oracle-bilateral", "oracle-nlm")


@dataclass(frozen=True)
class QualityConfig:
    """``scripts/quality_report.py``: every field is a flag."""

    data: str = field(default="data/heldout", metadata={"help": "held-out dataset (lbf datagen folder)"})
    out: str = field(default="out/quality", metadata={"help": "report folder (reruns resume)"})
    methods: tuple[str, ...] = field(default=("noisy", "nlm", "sure", "lwr", "rpf", "cbf", "lbf", "lbf-select",
                                              "oidn"),
                                     metadata={"help": "methods of the lbf.methods registry, in table order"})
    models: tuple[str, ...] = field(default=(), metadata={
        "help": "extra LBF rows NAME=MODEL.onnx (ablations, the paper preset's model, ...)"})
    model: Optional[str] = field(default=None, metadata={"help": "ONNX model of the 'lbf' row (default: shipped)"})
    spp: tuple[int, ...] = field(default=(4, 8, 16, 32), metadata={"help": "spp levels"})
    scenes: Optional[tuple[str, ...]] = field(default=None, metadata={
        "help": "scene ids to report (None: every scene of the manifest)"})
    border: int = field(default=8, metadata={"help": "pixels cropped on every side before every metric"})
    peer: str = field(default="oidn", metadata={"help": "method of the ratio column (geometric mean of ratios)"})
    oracle: bool = field(default=False, metadata={"help": "also fit the oracle-θ ceiling (slow: minutes per image)"})
    oracle_stride: int = field(default=3, metadata={"help": "oracle: fit and score every stride-th row/column"})
    oracle_iterations: int = field(default=80, metadata={"help": "oracle: Adam steps per pixel"})
    oracle_lr: float = field(default=0.3, metadata={"help": "oracle: Adam learning rate"})
    example_spp: int = field(default=4, metadata={"help": "spp level of the comparison image"})
    example_scenes: tuple[str, ...] = field(default=(), metadata={
        "help": "scene ids of the comparison image's rows (default: the first scene of glass, mixed, hard_lights)"})
    docs: bool = field(default=False, metadata={"help": "refresh docs_file's marked block and docs_images"})
    docs_file: str = field(default="docs/benchmarks.md", metadata={"help": "markdown file with the marked block"})
    docs_images: str = field(default="docs/images/eval", metadata={"help": "folder of the docs' quality images"})
    progress: bool = field(default=True, metadata={"help": "progress bar of lbf evaluate"})

    def __post_init__(self) -> None:
        if self.peer not in self.methods:
            raise UsageError(f"--peer {self.peer}: not among --methods")
        if self.example_spp not in self.spp:
            raise UsageError(f"--example-spp {self.example_spp}: not among --spp")


# ----------------------------------------------------------------- tables

def geomean(values: list[float]) -> float:
    """Geometric mean of positive values (NaN for none)."""
    return float(np.exp(np.mean(np.log(values)))) if values else math.nan


Table = dict[tuple[int, str, str], float]  # (spp, scene, method) -> value


def metric_tables(rows: list[ResultRow]) -> dict[str, Table]:
    """{"relmse", "psnr", "ssim"} -> value of every ok row."""
    out: dict[str, Table] = {"relmse": {}, "psnr": {}, "ssim": {}}
    for r in rows:
        if r.status == OK:
            for name in out:
                v = float(getattr(r, name))
                if math.isfinite(v):
                    out[name][(r.spp, r.scene, r.method)] = v
    return out


def ratio_to_peer(table: Table, spp: int, scenes: list[str], method: str, peer: str) -> tuple[float, int]:
    """(geometric mean over scenes of table[method] / table[peer], number of scenes with both > 0)."""
    vals = [table[(spp, s, method)] / table[(spp, s, peer)] for s in scenes
            if (spp, s, method) in table and table.get((spp, s, peer), 0.0) > 0 and table[(spp, s, method)] > 0]
    return geomean(vals), len(vals)


def _cell(v: float | None, fmt: str) -> str:
    return "–" if v is None or not math.isfinite(v) else fmt.format(v)


def _count(n: int, total: int) -> str:
    return "" if n == total else f" ({n}/{total})"


def markdown_report(rows: list[ResultRow], methods: list[str], scenes: list[str], spps: list[int], peer: str,
                    oracle_rows: Optional[list[dict]] = None) -> str:
    """The tables of quality.md (see the module docstring). ``oracle_rows``: lbf.train.oracle result rows."""
    t = metric_tables(rows)
    rel = t["relmse"]
    oracle: Table = {}
    if oracle_rows:
        for r in oracle_rows:
            if r.get("relmse_a", "") != "":
                oracle[(int(r["spp"]), r["scene"], r["method"])] = float(r["relmse_a"])
    o_methods = [m for m in ORACLE_METHODS if any(k[2] == m for k in oracle)]
    cols = methods + o_methods
    n = len(scenes)
    lines = [f"Geometric mean over the {n} scenes of each method's relMSE / {peer}'s relMSE (ε = 0.01; "
             "lower is better; a count in brackets when fewer scenes have both)", "",
             "| method | " + " | ".join(f"{s} spp" for s in spps) + " |", "|---" * (len(spps) + 1) + "|"]
    for m in cols:
        cells = []
        for spp in spps:
            g, k = ratio_to_peer(oracle if m in o_methods else rel, spp, scenes, m, peer)
            cells.append("–" if k == 0 else f"{g:.3f}{_count(k, n)}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "Mean over scenes of PSNR (dB) / SSIM (tonemapped)", "",
              "| method | " + " | ".join(f"{s} spp" for s in spps) + " |", "|---" * (len(spps) + 1) + "|"]
    for m in methods:
        cells = []
        for spp in spps:
            p = [t["psnr"][(spp, s, m)] for s in scenes if (spp, s, m) in t["psnr"]]
            q = [t["ssim"][(spp, s, m)] for s in scenes if (spp, s, m) in t["ssim"]]
            cells.append("–" if not p else f"{np.mean(p):.2f} / {np.mean(q):.3f}{_count(len(p), n)}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    for spp in spps:
        for name, title, fmt in (("relmse", "relMSE (ε = 0.01)", "{:.4f}"), ("psnr", "PSNR (dB, tonemapped)", "{:.2f}"),
                                 ("ssim", "SSIM (tonemapped)", "{:.3f}")):
            use = cols if name == "relmse" else methods
            lines += ["", f"**{spp} spp, {title}**", "", "| scene | " + " | ".join(use) + " |",
                      "|---" * (len(use) + 1) + "|"]
            for s in scenes:
                cells = [_cell((oracle if m in o_methods else t[name]).get((spp, s, m)), fmt) for m in use]
                lines.append(f"| {s} | " + " | ".join(cells) + " |")
            if name == "relmse":
                cells = []
                for m in use:
                    g, k = ratio_to_peer(oracle if m in o_methods else rel, spp, scenes, m, peer)
                    cells.append("–" if k == 0 else f"{g:.3f}{_count(k, n)}")
                lines.append(f"| geo-mean ratio to {peer} | " + " | ".join(cells) + " |")
            else:
                cells = []
                for m in use:
                    v = [t[name][(spp, s, m)] for s in scenes if (spp, s, m) in t[name]]
                    cells.append("–" if not v else fmt.format(float(np.mean(v))) + _count(len(v), n))
                lines.append("| mean | " + " | ".join(cells) + " |")
    if o_methods:
        lines += ["", f"The oracle columns ({', '.join(o_methods)}) are fitted to and scored against the dataset's "
                  "reference on the oracle's stride grid (lbf.train.oracle); their ratio uses "
                  f"{peer}'s score on the same grid. The other columns use the full crop."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------- images

def _label_strip(names: list[str], tile: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (tile * len(names), 14), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    for i, name in enumerate(names):
        draw.text((i * tile + 3, 1), name[: max(1, tile // 6)], fill=(0, 0, 0))
    return np.asarray(img)


def comparison_image(rows_images: list[list[np.ndarray]], names: list[str]) -> np.ndarray:
    """(H, W, 3) uint8 grid: a label strip, then one row per scene of tonemapped (h, w, 3) linear tiles."""
    from lbf.metrics import tonemap

    h, w = rows_images[0][0].shape[:2]
    grid = [np.concatenate([(tonemap(im) * 255 + 0.5).astype(np.uint8) for im in row], axis=1)
            for row in rows_images]
    return np.concatenate([_label_strip(names, w)] + grid, axis=0)


def _example_scenes(cfg: QualityConfig, scenes: list) -> list:
    if cfg.example_scenes:
        by_id = {s.id: s for s in scenes}
        missing = [s for s in cfg.example_scenes if s not in by_id]
        if missing:
            raise UsageError(f"--example-scenes: no scene {', '.join(missing)} in {cfg.data}")
        return [by_id[s] for s in cfg.example_scenes]
    picked = [next(s for s in scenes if s.family == f) for f in EXAMPLE_FAMILIES if any(s.family == f for s in scenes)]
    return picked or scenes[:3]


def write_example(cfg: QualityConfig, ev, methods: list[str], path: Path) -> Path:
    """The comparison image at cfg.example_spp: columns = methods with an output, then the reference."""
    from PIL import Image

    from lbf.evaluate.runner import output_path
    from lbf.exr import read_reference, read_rgb
    from lbf.fsutil import atomic_path
    from lbf.metrics import crop_border

    spp = cfg.example_spp
    chosen = _example_scenes(cfg, ev.scenes)
    cols = [m for m in methods if all(output_path(cfg_eval_out(cfg), s.id, spp, m).exists() for s in chosen)]
    grid = []
    for s in chosen:
        row = [read_rgb(output_path(cfg_eval_out(cfg), s.id, spp, m)) for m in cols]
        row.append(read_reference(s.reference_path).mean)
        grid.append([crop_border(im, cfg.border) for im in row])
    img = comparison_image(grid, cols + ["reference"])
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Image.fromarray(img).save(tmp, format="PNG")
    return path


def cfg_eval_out(cfg: QualityConfig) -> Path:
    return Path(cfg.out) / "eval"


# ----------------------------------------------------------------- docs

def replace_marked_block(text: str, block: str, where: str) -> str:
    """``text`` with everything between BEGIN_MARK and END_MARK replaced by ``block`` (UsageError if absent)."""
    a, b = text.find(BEGIN_MARK), text.find(END_MARK)
    if a < 0 or b < a:
        raise UsageError(f"{where}: no '{BEGIN_MARK}' ... '{END_MARK}' block to refresh")
    return text[: a + len(BEGIN_MARK)] + "\n" + block.rstrip("\n") + "\n" + text[b:]


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# ----------------------------------------------------------------- run

def run_quality_report(cfg: QualityConfig, command: str = "", log: Callable[[str], None] = print) -> Path:
    """Evaluate, (optionally) fit the oracle, write quality.md and the images; returns quality.md's path."""
    import csv

    from lbf.evaluate.config import EvaluateConfig
    from lbf.evaluate.report import build_report
    from lbf.evaluate.runner import run_evaluation
    from lbf.fsutil import atomic_path, write_text_atomic

    out = Path(cfg.out)
    ecfg = EvaluateConfig(data=cfg.data, out=str(cfg_eval_out(cfg)), methods=tuple(cfg.methods), models=cfg.models,
                          model=cfg.model, spp=tuple(cfg.spp), border=cfg.border, equal_time=False, scenes=cfg.scenes,
                          compare_spp=(cfg.example_spp,), progress=cfg.progress)
    ev = run_evaluation(ecfg, log=lambda m: log(f"evaluate: {m}"))
    build_report(ev)
    methods = ev.method_order
    oracle_rows = None
    if cfg.oracle:
        from lbf.train.oracle import OracleConfig, run as run_oracle

        ocfg = OracleConfig(data=cfg.data, out=str(out / "oracle"), spp=tuple(cfg.spp), border=cfg.border,
                            scenes=tuple(cfg.scenes or ()),
                            stride=cfg.oracle_stride, iterations=cfg.oracle_iterations, lr=cfg.oracle_lr,
                            model=cfg.model or "")
        run_oracle(ocfg, log=lambda m: log(f"oracle: {m}"))
        with open(out / "oracle" / "results.csv", newline="") as f:
            oracle_rows = list(csv.DictReader(f))
    scenes = [s.id for s in ev.scenes]
    spps = [s for s in cfg.spp if any(r.spp == s for r in ev.rows)]
    head = [f"Generated by `{command or 'scripts/quality_report.py'}` at commit {_commit()} "
            f"on `{cfg.data}` ({len(scenes)} scenes: {', '.join(scenes)}), {cfg.border}-px border crop.", ""]
    text = "\n".join(head) + "\n" + markdown_report(ev.rows, methods, scenes, spps, cfg.peer, oracle_rows)
    images = out / "images"
    images.mkdir(parents=True, exist_ok=True)
    for name in ("error_vs_spp.png", "quality_vs_time.png"):
        with atomic_path(images / name) as tmp:
            shutil.copyfile(cfg_eval_out(cfg) / "figures" / name, tmp)
    example = write_example(cfg, ev, methods, images / f"example_{cfg.example_spp}spp.png")

    def with_images(folder: str) -> str:
        return text + (f"\n![error vs spp]({folder}/error_vs_spp.png)\n\n{cfg.example_spp} spp, tonemapped, "
                       f"{cfg.border}-px border removed (columns: each method, then the reference):\n\n"
                       f"![{cfg.example_spp} spp comparison]({folder}/{example.name})\n")

    md = out / "quality.md"
    write_text_atomic(md, with_images("images"))
    if cfg.docs:
        docs_file = Path(cfg.docs_file)
        dest = Path(cfg.docs_images)
        rel = Path(os.path.relpath(dest.resolve(), docs_file.resolve().parent)).as_posix()
        new = replace_marked_block(docs_file.read_text(), with_images(rel), str(docs_file))
        dest.mkdir(parents=True, exist_ok=True)
        for p in sorted(images.glob("*.png")):
            with atomic_path(dest / p.name) as tmp:
                shutil.copyfile(p, tmp)
        write_text_atomic(docs_file, new)
        log(f"refreshed {docs_file} and {dest}")
    return md
