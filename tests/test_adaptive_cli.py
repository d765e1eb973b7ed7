"""`lbf render --adaptive`: an adaptive render of an XML scene, its sample map, and one-line errors."""
from __future__ import annotations

import numpy as np
import pytest

from lbf import exr
from lbf.cli import main as lbf_main

from test_render_cli import _write


def test_adaptive_render_writes_buffers_with_counts_and_a_sample_map(mitsuba_variant, tmp_path, capsys):
    from PIL import Image

    scene = _write(tmp_path)
    out, png = tmp_path / "a.exr", tmp_path / "a_spp.png"
    rc = lbf_main(["render", str(scene), "--spp", "8", "--adaptive", "lbf", "--initial-spp", "4",
                   "--iterations", "2", "--out", str(out), "--sample-map", str(png), "--seed", "3"])
    assert rc == 0, capsys.readouterr().err
    assert "iteration 2/2" in capsys.readouterr().err
    b = exr.read_buffers(out)
    assert b.spp == 8 and b.spp_map.sum() == 8 * 24 * 16 and b.spp_map.min() >= 4
    assert b.attributes["adaptive"] == "lbf"
    assert Image.open(png).size == (24, 16)


@pytest.mark.parametrize("extra,expect", [
    (["--spp", "7", "--adaptive", "lbf"], "even"),
    (["--spp", "2", "--adaptive", "lbf", "--initial-spp", "2"], "even mean count >= 4"),
    (["--spp", "8", "--adaptive", "lbf", "--initial-spp", "3"], "--initial-spp 3"),
    (["--spp", "8", "--adaptive", "lbf", "--initial-spp", "12"], "below the budget"),
    (["--spp", "8", "--adaptive", "lbf", "--iterations", "0"], "--iterations 0"),
    (["--spp", "8", "--adaptive", "lbf", "--max-spp", "6"], "--max-spp 6"),
    (["--spp", "8", "--adaptive", "lbf", "--initial-spp", "8"], "below the budget"),
    (["--spp", "8", "--adaptive", "magic"], "unknown --adaptive strategy 'magic'"),
    (["--spp", "8", "--adaptive", "nlm"], "no error estimate"),
    (["--spp", "8", "--sample-map", "m.png"], "--sample-map needs --adaptive"),
    (["--spp", "8", "--clip-quantile", "0.9"], "--clip-quantile needs --adaptive"),
    (["--spp", "8", "--adaptive", "lbf", "--clip-quantile", "1.5"], "--clip-quantile must be in (0, 1]"),
    (["--spp", "8", "--adaptive", "lbf", "--clip-quantile", "0"], "--clip-quantile must be in (0, 1]"),
    (["--spp", "8", "--adaptive", "uniform", "--samples"], "--samples cannot"),
])
def test_adaptive_bad_input_is_one_line_exit_2(mitsuba_variant, tmp_path, capsys, extra, expect):
    rc = lbf_main(["render", str(_write(tmp_path)), "--out", str(tmp_path / "o.exr")] + extra)
    err = capsys.readouterr().err
    assert rc == 2 and expect in err and err.count("\n") == 1
    assert not (tmp_path / "o.exr").exists()


def test_adaptive_scene_without_sensor_is_one_line(mitsuba_variant, tmp_path, capsys):
    p = _write(tmp_path, "n.xml", text='<scene version="3.0.0"><shape type="sphere"/></scene>')
    rc = lbf_main(["render", str(p), "--spp", "8", "--adaptive", "lbf", "--out", str(tmp_path / "o.exr")])
    err = capsys.readouterr().err
    assert rc == 2 and "no sensor" in err and err.count("\n") == 1


def test_interrupted_adaptive_render_leaves_no_output(mitsuba_variant, tmp_path, monkeypatch):
    import lbf.datagen.adaptive as ad

    calls = []

    def interrupt(*a, **k):
        calls.append(1)
        if len(calls) == 2:  # after the initial pass, during the first adaptive iteration
            raise KeyboardInterrupt
        return orig(*a, **k)

    orig = ad.ProgressiveRender.add
    monkeypatch.setattr(ad.ProgressiveRender, "add", lambda self, c: interrupt(self, c))
    rc = lbf_main(["render", str(_write(tmp_path)), "--spp", "8", "--adaptive", "uniform",
                   "--out", str(tmp_path / "o.exr"), "--sample-map", str(tmp_path / "m.png")])
    assert rc != 0 and len(calls) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.xml"]


@pytest.mark.parametrize("extra,expect", [
    (["--adaptive", "magic"], "unknown --adaptive strategy 'magic'"),
    (["--adaptive", "nlm"], "no error estimate"),
    (["--adaptive", "lbf", "--spp", "2", "8"], "--spp level 2"),
    (["--adaptive", "lbf", "--spp", "8", "--samples-spp", "8"], "--samples-spp must be 0"),
])
def test_datagen_adaptive_bad_input_is_one_line_exit_2(tmp_path, capsys, extra, expect):
    out = tmp_path / "ds"
    rc = lbf_main(["datagen", "--out", str(out), "--scenes", "1", "--res", "16", "16", "--ref-spp", "8",
                   "--no-progress"] + extra)
    err = capsys.readouterr().err
    assert rc == 2 and expect in err and err.count("\n") == 1, err
    assert not out.exists() or not any(out.rglob("*.exr"))


def _datagen_adaptive(tmp_path, families):
    from lbf.dataset import load_manifest
    from lbf.datagen.datagen import DatagenConfig, generate

    out = tmp_path / "ds"
    cfg = DatagenConfig(out=str(out), scenes=len(families), spp=(4, 8), ref_spp=8, res=(20, 16), seed=3,
                        families=families, samples_spp=(0,), progress=False, adaptive="threshold")
    cfg.validate()
    assert generate(cfg).rendered == 3 * len(families)
    m = load_manifest(out)
    assert m.config["adaptive"] == "threshold"
    for s in m.scenes:
        for level in (4, 8):
            b = exr.read_buffers(s.buffer_path(level))
            assert b.spp == level and b.spp_map.sum() == level * 320 and b.attributes["adaptive"] == "threshold"


@pytest.mark.slow
def test_datagen_adaptive_motion_scene(tmp_path, mitsuba_variant):
    _datagen_adaptive(tmp_path, ("motion",))


def test_datagen_adaptive_levels(tmp_path, mitsuba_variant, capsys):
    _datagen_adaptive(tmp_path, ("glossy",))
    # bad levels / strategies are one-line exit-2 errors
    rc = lbf_main(["datagen", "--out", str(tmp_path / "x"), "--spp", "2", "--adaptive", "lbf"])
    err = capsys.readouterr().err
    assert rc == 2 and "even mean count >= 4" in err and err.count("\n") == 1
    rc = lbf_main(["datagen", "--out", str(tmp_path / "x"), "--spp", "8", "--adaptive", "nope"])
    assert rc == 2 and "unknown --adaptive strategy" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["gem", "rdfc", "amld"])
def test_adaptive_render_with_each_baselines_own_error_estimate(mitsuba_variant, tmp_path, capsys, method):
    """GEM, RDFC and AMLD drive `lbf render --adaptive` through their own error_estimate."""
    out = tmp_path / f"{method}.exr"
    rc = lbf_main(["render", str(_write(tmp_path)), "--spp", "8", "--adaptive", method, "--initial-spp", "4",
                   "--out", str(out), "--seed", "5"])
    assert rc == 0, capsys.readouterr().err
    b = exr.read_buffers(out)
    assert b.attributes["adaptive"] == method
    assert b.spp_map.sum() == 8 * 24 * 16 and b.spp_map.min() >= 4
    assert b.spp_map.max() > b.spp_map.min()  # the estimate moved samples: not a uniform render


@pytest.mark.parametrize("flag,expect", [([], "default"), (["--clip-quantile", "0.7"], 0.7),
                                         (["--clip-quantile", "1"], 1.0)])
def test_adaptive_render_passes_the_clip_quantile(mitsuba_variant, tmp_path, monkeypatch, flag, expect):
    import lbf.datagen.adaptive as ad

    seen = {}

    class Stop(Exception):
        pass

    def fake(scene, budget, seed, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(ad, "render_adaptive", fake)
    with pytest.raises(Stop):
        lbf_main(["render", str(_write(tmp_path)), "--spp", "8", "--adaptive", "lbf",
                  "--out", str(tmp_path / "o.exr")] + flag)
    assert seen["clip_quantile"] == expect
