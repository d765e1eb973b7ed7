"""`lbf evaluate --sampling`: strategies x denoisers at equal budget and equal time, with sampling maps."""
from __future__ import annotations

import csv
import re

import numpy as np
import pytest

from lbf.cli import main as lbf_main


def test_equal_time_spp_buys_even_extra_samples():
    from lbf.datagen.sampling_set import equal_time_spp

    # 8 spp took 1.0 s: 0.125 s per spp; 0.6 s more buys 4.8 spp -> 4 (even, rounded down)
    assert equal_time_spp(8, 1.0, 1.6) == 12
    assert equal_time_spp(8, 1.0, 1.74) == 12 and equal_time_spp(8, 1.0, 1.76) == 14
    assert equal_time_spp(8, 1.0, 0.5) == 8  # a strategy faster than uniform: no extra samples
    assert equal_time_spp(8, 0.0, 3.0) == 8  # no timing: the budget itself


@pytest.mark.parametrize("extra,expect", [
    (["--xml", "a.xml"], "--xml needs --sampling"),
    (["--sampling", "uniform", "lbf", "--spp", "8"], "exactly one of --xml"),
    (["--sampling", "uniform", "--xml", "a.xml", "--data", "d", "--spp", "8"], "exactly one of --xml"),
    (["--sampling", "uniform", "--xml", "a.xml", "--spp", "4"], "below the budget"),
    (["--sampling", "magic", "--xml", "a.xml", "--spp", "8"], "unknown --adaptive strategy 'magic'"),
    (["--sampling", "nlm", "--xml", "a.xml", "--spp", "8"], "no error estimate"),
])
def test_bad_sampling_options_are_one_line_exit_2(tmp_path, capsys, extra, expect):
    rc = lbf_main(["evaluate", "--out", str(tmp_path / "r")] + extra)
    err = capsys.readouterr().err
    assert rc == 2 and expect in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_sampling_report_has_a_row_per_strategy_and_denoiser_and_the_maps(mitsuba_variant, tmp_path, capsys):
    from lbf import exr
    from test_render_cli import _write

    scene = _write(tmp_path)
    out = tmp_path / "rep"
    strategies, denoisers = ["uniform", "threshold", "lbf", "sure"], ["lbf", "sure", "oidn"]
    rc = lbf_main(["evaluate", "--sampling", *strategies, "--xml", str(scene), "--res", "32", "32", "--spp", "8",
                   "--ref-spp", "32", "--border", "2", "--methods", *denoisers, "--out", str(out), "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    rows = list(csv.DictReader(open(out / "sampling.csv")))
    assert sorted((r["strategy"], r["denoiser"]) for r in rows) == sorted(
        (s, d) for s in strategies for d in denoisers)
    for r in rows:
        assert float(r["relmse"]) > 0 and int(r["equal_time_spp"]) >= 8 and int(r["equal_time_spp"]) % 2 == 0
        assert float(r["equal_time_relmse"]) > 0  # the uniform render at that count was denoised too
        if r["strategy"] == "uniform":
            assert float(r["ratio_equal_budget"]) == 1.0 and r["equal_time_spp"] == "8"
    for s in strategies:  # every strategy spends exactly the mean budget
        b = exr.read_buffers(out / "inputs" / "scenes" / f"scene~{s}" / "spp0008.exr")
        assert b.pixel_spp.mean() == 8
    page = (out / "report.html").read_text()
    table = page[page.index("<table class='results sampling'>"):]
    table = table[:table.index("</table>")]
    assert table.count("<tr>") == 1 + len(strategies) * len(denoisers)
    for s in strategies:
        assert f"alt='sampling map {s}'" in page
        for d in denoisers:
            assert f"alt='{s} {d}'" in page  # the denoised image beside the map
    assert len(re.findall(r"<img alt='sampling map", page)) == len(strategies)
    assert np.isfinite([float(r["ratio_equal_time"]) for r in rows]).all()


def test_two_xml_files_with_one_name_are_refused(tmp_path):
    from lbf.datagen.sampling_set import xml_scenes
    from lbf.errors import UsageError

    with pytest.raises(UsageError, match="two scene files named scene"):
        xml_scenes((str(tmp_path / "a" / "scene.xml"), str(tmp_path / "b" / "scene.xml")), None)
