"""scripts/quality_report.py (lbf.evaluate.quality) and lbf evaluate --models on a tiny synthetic dataset."""
from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from lbf import methods as methods_mod
from lbf.evaluate.config import EvaluateConfig, EvaluateConfigError
from lbf.evaluate.quality import BEGIN_MARK, END_MARK, QualityConfig, geomean, run_quality_report
from lbf.evaluate.results import read_results
from lbf.evaluate.runner import EvaluateError, run_evaluation
from lbf.exr import read_rgb
from test_evaluate import SPPS, make_dataset

ROOT = Path(__file__).resolve().parents[1]


class Scaled:
    """The noisy colour times a factor; the factor is the text of the 'model' file (a stand-in for lbf)."""

    name = "lbf"
    needs_samples = False

    def __init__(self, model: str | None = None) -> None:
        self.factor = float(Path(model).read_text()) if model else 1.0

    def denoise(self, buffers):
        return buffers.color * np.float32(self.factor)


class Blur:
    """A 3x3 box blur of the noisy colour: the peer (lower error than the input on the synthetic scenes)."""

    name = "blur"
    needs_samples = False

    def denoise(self, buffers):
        c = np.pad(buffers.color, ((1, 1), (1, 1), (0, 0)), mode="edge")
        h, w = buffers.color.shape[:2]
        return sum(c[i:i + h, j:j + w] for i in range(3) for j in range(3)) / np.float32(9)


@pytest.fixture
def registry(monkeypatch):
    monkeypatch.setitem(methods_mod.METHODS, "lbf", f"{__name__}:Scaled")
    monkeypatch.setitem(methods_mod.METHODS, "blur", f"{__name__}:Blur")
    return methods_mod.METHODS


def _model(tmp_path: Path, name: str, factor: float) -> str:
    p = tmp_path / f"{name}.onnx"
    p.write_text(str(factor))
    return str(p)


def _table(md: str, title: str) -> tuple[list[str], dict[str, list[str]]]:
    """(header cells, {first cell: row cells}) of the markdown table under the bold line ``title``."""
    lines = md.split(f"**{title}**\n\n", 1)[1].split("\n\n", 1)[0].splitlines()
    split = lambda line: [c.strip() for c in line.strip("|").split("|")]  # noqa: E731
    rows = [split(line) for line in lines[2:]]
    return split(lines[0])[1:], {r[0]: r[1:] for r in rows}


def test_named_models_rows(tmp_path, registry):
    data = make_dataset(tmp_path / "data")
    a, b = _model(tmp_path, "a", 0.5), _model(tmp_path, "b", 2.0)
    cfg = EvaluateConfig(data=str(data.root), out=str(tmp_path / "ev"), methods=("noisy", "lbf"), spp=SPPS,
                         border=4, progress=False, equal_time=False, models=(f"half={a}", f"double={b}"))
    ev = run_evaluation(cfg)
    assert ev.method_order == ["noisy", "lbf", "half", "double"]
    rows = {r.key: r for r in read_results(tmp_path / "ev" / "results.csv")}
    for s in data.scenes:
        noisy = read_rgb(tmp_path / "ev" / "outputs" / s.id / "spp0004" / "noisy.exr")
        for name, factor in (("lbf", 1.0), ("half", 0.5), ("double", 2.0)):
            out = read_rgb(tmp_path / "ev" / "outputs" / s.id / "spp0004" / f"{name}.exr")
            np.testing.assert_allclose(out, noisy * factor, rtol=1e-6)
            assert rows[(s.id, 4, name)].status == "ok"
        assert rows[(s.id, 4, "lbf")].relmse == rows[(s.id, 4, "noisy")].relmse
        assert rows[(s.id, 4, "half")].relmse != rows[(s.id, 4, "double")].relmse
    # a name keeps its file in a report folder; a new name may be added
    with pytest.raises(EvaluateError, match="half"):
        run_evaluation(EvaluateConfig(**{**cfg.__dict__, "models": (f"half={b}",)}))
    run_evaluation(EvaluateConfig(**{**cfg.__dict__, "models": (f"half={a}", f"third={a}")}))


@pytest.mark.parametrize("entry, message", [("nofile", "NAME=MODEL"), ("=x.onnx", "NAME=MODEL"),
                                            ("lbf=x.onnx", "method name"), ("a b=x.onnx", "NAME=MODEL")])
def test_named_models_bad_entries(entry, message):
    with pytest.raises(EvaluateConfigError, match=message):
        EvaluateConfig(data="d", out="o", models=(entry,))
    with pytest.raises(EvaluateConfigError, match="taken"):
        EvaluateConfig(data="d", out="o", models=("x=a.onnx", "x=b.onnx"))


def test_quality_report_tables_images_and_docs(tmp_path, registry):
    data = make_dataset(tmp_path / "data", n_scenes=3)
    half = _model(tmp_path, "half", 0.5)
    docs = tmp_path / "docs" / "bench.md"
    docs.parent.mkdir()
    docs.write_text(f"# Bench\n\nbefore\n{BEGIN_MARK}\nold table\n{END_MARK}\nafter\n")
    cfg = QualityConfig(data=str(data.root), out=str(tmp_path / "q"), methods=("noisy", "lbf", "blur"),
                        models=(f"half={half}",), spp=SPPS, border=4, peer="blur", example_spp=4,
                        docs=True, docs_file=str(docs), docs_images=str(tmp_path / "docs" / "images" / "eval"),
                        progress=False)
    md_path = run_quality_report(cfg, command="quality_report.py --test", log=lambda m: None)
    md = md_path.read_text()
    rows = list(csv.DictReader(open(tmp_path / "q" / "eval" / "results.csv")))
    rel = {(r["scene"], int(r["spp"]), r["method"]): float(r["relmse_eps0.01"]) for r in rows}
    scenes = [s.id for s in data.scenes]
    for spp in SPPS:
        header, table = _table(md, f"{spp} spp, relMSE (ε = 0.01)")
        assert header == ["noisy", "lbf", "blur", "half"]
        assert list(table) == scenes + ["geo-mean ratio to blur"]
        for s in scenes:
            assert table[s] == [f"{rel[(s, spp, m)]:.4f}" for m in header]
        # the ratio row against a hand computation from results.csv
        for j, m in enumerate(header):
            want = math.exp(sum(math.log(rel[(s, spp, m)] / rel[(s, spp, "blur")]) for s in scenes) / len(scenes))
            assert table["geo-mean ratio to blur"][j] == f"{want:.3f}"
        assert table["geo-mean ratio to blur"][2] == "1.000"
        header, table = _table(md, f"{spp} spp, SSIM (tonemapped)")
        ssim = [float(r["ssim_tonemapped"]) for r in rows if int(r["spp"]) == spp and r["method"] == "noisy"]
        assert table["mean"][0] == f"{np.mean(ssim):.3f}"
    # the summary table holds the same ratios
    summary = md.split("| method | 4 spp | 8 spp |\n|---|---|---|\n", 1)[1].split("\n\n", 1)[0].splitlines()
    noisy8 = math.exp(np.mean([math.log(rel[(s, 8, "noisy")] / rel[(s, 8, "blur")]) for s in scenes]))
    assert summary[0].startswith("| noisy |") and summary[0].split("|")[3].strip() == f"{noisy8:.3f}"
    assert geomean([2.0, 8.0]) == pytest.approx(4.0)
    # images: the example grid has a label strip plus one row per scene (3 synthetic scenes, no glass family)
    from PIL import Image

    img = np.asarray(Image.open(tmp_path / "q" / "images" / "example_4spp.png"))
    tile = 32 - 2 * 4
    assert img.shape == (14 + 3 * tile, 5 * tile, 3)  # noisy lbf blur half + reference
    assert (tmp_path / "q" / "images" / "error_vs_spp.png").stat().st_size > 1000
    # --docs: the marked block holds quality.md with paths relative to the docs file; the rest is kept
    text = docs.read_text()
    assert text.startswith("# Bench\n\nbefore\n" + BEGIN_MARK + "\nGenerated by `quality_report.py --test`")
    assert text.endswith(END_MARK + "\nafter\n") and "old table" not in text
    assert "(images/eval/example_4spp.png)" in text and "(images/example_4spp.png)" in md
    assert sorted(p.name for p in (tmp_path / "docs" / "images" / "eval").iterdir()) == [
        "error_vs_spp.png", "example_4spp.png", "quality_vs_time.png"]


def test_quality_report_cli_errors(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import quality_report
    finally:
        sys.path.pop(0)
    from lbf.errors import run_cli

    assert run_cli("quality_report", quality_report.main, ["--data", str(tmp_path), "--peer", "nope"]) == 2
    assert "--peer nope: not among --methods" in capsys.readouterr().err
    docs = tmp_path / "d.md"
    docs.write_text("no markers\n")
    from lbf.errors import UsageError
    from lbf.evaluate.quality import replace_marked_block

    with pytest.raises(UsageError, match="quality-report:begin"):
        replace_marked_block(docs.read_text(), "x", str(docs))


def test_named_models_as_cluster_tasks(tmp_path, registry, monkeypatch):
    """--models rows through lbf.evaluate.cluster (in-process executor): the model bytes travel with the task."""
    import lbf.executor
    from lbf.executor import LocalExecutor

    monkeypatch.setattr(lbf.executor, "make_executor", lambda *a, **k: LocalExecutor(1))
    data = make_dataset(tmp_path / "data")
    a = _model(tmp_path, "a", 0.5)

    def run(out: str, ray: str = ""):
        cfg = EvaluateConfig(data=str(data.root), out=str(tmp_path / out), methods=("noisy",), spp=(4,), border=4,
                             progress=False, equal_time=False, warmup=False, ray_address=ray,
                             models=(f"half={a}", f"gone={tmp_path / 'missing.onnx'}"))
        return {r.key: r for r in run_evaluation(cfg).rows}

    local, remote = run("local"), run("ray", "fake:1")
    for s in data.scenes:
        assert remote[(s.id, 4, "half")].status == "ok"
        assert remote[(s.id, 4, "half")].relmse == local[(s.id, 4, "half")].relmse
        assert remote[(s.id, 4, "half")].relmse != remote[(s.id, 4, "noisy")].relmse
        assert local[(s.id, 4, "gone")].status == remote[(s.id, 4, "gone")].status == "failed"
        assert "missing.onnx" in remote[(s.id, 4, "gone")].error


def test_markdown_oracle_columns_use_the_grid_peer():
    """Oracle columns come from lbf.train.oracle rows (relmse_a, stride grid) and divide by the peer's grid score."""
    from lbf.evaluate.quality import markdown_report
    from lbf.evaluate.results import ResultRow

    rows = [ResultRow("s0", "f", 4, "oidn", "ok", relmse=0.01, psnr=30.0, ssim=0.9),
            ResultRow("s1", "f", 4, "oidn", "ok", relmse=0.04, psnr=31.0, ssim=0.8),
            ResultRow("s0", "f", 4, "lbf", "ok", relmse=0.02, psnr=29.0, ssim=0.85),
            ResultRow("s1", "f", 4, "lbf", "failed")]
    grid = [{"scene": "s0", "spp": "4", "method": "oidn", "relmse_a": "0.02"},
            {"scene": "s1", "spp": "4", "method": "oidn", "relmse_a": "0.05"},
            {"scene": "s0", "spp": "4", "method": "oracle-bilateral", "relmse_a": "0.005"},
            {"scene": "s1", "spp": "4", "method": "oracle-bilateral", "relmse_a": "0.0125"},
            {"scene": "s0", "spp": "4", "method": "lbf", "relmse_a": "0.03"}]
    md = markdown_report(rows, ["lbf", "oidn"], ["s0", "s1"], [4], "oidn", grid)
    header, table = _table(md, "4 spp, relMSE (ε = 0.01)")
    assert header == ["lbf", "oidn", "oracle-bilateral"]
    assert table["s0"] == ["0.0200", "0.0100", "0.0050"] and table["s1"] == ["–", "0.0400", "0.0125"]
    # lbf: one scene (2.0); oracle: 0.005/0.02 and 0.0125/0.05 = 0.25 on the grid, not 0.5 against the full crop
    assert table["geo-mean ratio to oidn"] == ["2.000 (1/2)", "1.000", "0.250"]
    _h, psnr = _table(md, "4 spp, PSNR (dB, tonemapped)")
    assert psnr["mean"] == ["29.00 (1/2)", "30.50"]


def _data_and_shipped_model(tmp_path, monkeypatch):
    """A tiny dataset and a stand-in for the shipped default model (the registry's Scaled reads its factor)."""
    import lbf.inference.method as inference_method

    shipped = tmp_path / "shipped.onnx"
    shipped.write_text("1.0")
    monkeypatch.setattr(inference_method, "DEFAULT_MODEL", shipped)
    return make_dataset(tmp_path / "data"), shipped


def test_a_changed_model_file_recomputes_its_rows(tmp_path, registry, monkeypatch):
    """Rows of a model-backed method (lbf with --model or the shipped default, --models rows) are tied to the
    model file's bytes: a newly shipped default or an edited --model file recomputes exactly those rows."""
    data, shipped = _data_and_shipped_model(tmp_path, monkeypatch)
    cfg = EvaluateConfig(data=str(data.root), out=str(tmp_path / "ev"), methods=("noisy", "lbf"), spp=SPPS,
                         border=4, progress=False, equal_time=False)
    rows_per_method = len(data.scenes) * len(SPPS)
    assert run_evaluation(cfg).ran == 2 * rows_per_method
    assert run_evaluation(cfg).ran == 0  # nothing changed: every row kept
    shipped.write_text("1.00")  # same meaning, other bytes: a new default model was shipped
    ev = run_evaluation(cfg)
    assert (ev.ran, ev.kept) == (rows_per_method, rows_per_method)
    # an explicit --model: editing the file recomputes, and the new output is what the new file gives
    mine = Path(_model(tmp_path, "mine", 0.5))
    other = str(tmp_path / "ev2")
    run_evaluation(EvaluateConfig(**{**cfg.__dict__, "out": other, "model": str(mine)}))
    mine.write_text("0.25")
    assert run_evaluation(EvaluateConfig(**{**cfg.__dict__, "out": other, "model": str(mine)})).ran == rows_per_method
    s = data.scenes[0]
    noisy = read_rgb(Path(other) / "outputs" / s.id / "spp0004" / "noisy.exr")
    np.testing.assert_allclose(read_rgb(Path(other) / "outputs" / s.id / "spp0004" / "lbf.exr"), noisy * 0.25,
                               rtol=1e-6)


def test_a_changed_selector_recomputes_the_lbf_select_rows(tmp_path, registry, monkeypatch):
    """lbf-select blends with the selector beside its model: a new NAME.selector.json recomputes its rows (and
    only its rows)."""
    from lbf.filter.selector import selector_path_for

    monkeypatch.setitem(methods_mod.METHODS, "lbf-select", f"{__name__}:Scaled")
    data, shipped = _data_and_shipped_model(tmp_path, monkeypatch)
    cfg = EvaluateConfig(data=str(data.root), out=str(tmp_path / "ev"), methods=("lbf", "lbf-select"), spp=SPPS,
                         border=4, progress=False, equal_time=False)
    rows_per_method = len(data.scenes) * len(SPPS)
    assert run_evaluation(cfg).ran == 2 * rows_per_method
    selector_path_for(shipped).write_text("{}")  # a selector appears beside the model
    ev = run_evaluation(cfg)
    assert (ev.ran, ev.kept) == (rows_per_method, rows_per_method)
    assert run_evaluation(cfg).ran == 0
