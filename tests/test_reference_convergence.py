"""References rendered to an error target: the round schedule, exact merging, the manifest entry, resumption."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lbf.stats import error_summary, relative_std_error


def test_relative_std_error_by_hand():
    mean = np.array([[[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]], np.float32)
    var = np.array([[[1e-4, 1e-4, 1e-4], [1e-4, 4e-4, 1e-4]]], np.float32)
    err = relative_std_error(mean, var, eps=0.01)
    assert err.shape == (1, 2) and err.dtype == np.float32
    assert err[0, 0] == pytest.approx(math.sqrt(1e-4 / 1.01), rel=1e-6)
    assert err[0, 1] == pytest.approx(math.sqrt((6e-4 / 3) / 0.01), rel=1e-6)
    s = error_summary(np.array([[0.0, 1.0], [2.0, 3.0]]))
    assert s["mean"] == 1.5 and s["max"] == 3.0 and s["p95"] == pytest.approx(2.85)
    with pytest.raises(ValueError):
        relative_std_error(mean, var[..., :2])


def test_next_round_schedule_by_hand():
    from lbf.datagen.renderer import next_reference_spp

    # at or below the target, or at the cap: stop
    assert next_reference_spp(1024, 0.01, 0.01, 8192) == 1024
    assert next_reference_spp(8192, 0.5, 0.01, 8192) == 8192
    assert next_reference_spp(1024, float("nan"), 0.01, 8192) == 1024
    # 2 % -> 1 %: 4x the samples, times the 1.1 margin = 4505.6 -> capped at 4x = 4096
    assert next_reference_spp(1024, 0.02, 0.01, 16384) == 4096
    # 1.2 % -> 1 %: 1024 * 1.44 * 1.1 = 1622.0 -> whole 128-spp passes: 1664
    assert next_reference_spp(1024, 0.012, 0.01, 16384) == 1664
    # barely above: at least 1.25x (1280)
    assert next_reference_spp(1024, 0.0101, 0.01, 16384) == 1280
    # the cap wins over the prediction
    assert next_reference_spp(4096, 0.05, 0.01, 6000) == 6000
    # small totals step in multiples of the total: 16 -> 4x = 64
    assert next_reference_spp(16, 0.1, 0.01, 512, pass_spp=128) == 64


def test_round_seeds_never_repeat():
    from lbf.datagen.renderer import round_seed

    seeds = [round_seed(77, r) for r in range(50)]
    assert seeds[0] == 77 and len(set(seeds)) == 50


@pytest.fixture
def cornell(mitsuba_variant):
    from lbf.datagen.scenes import make_scene

    return make_scene("soft_shadows", 2, 16, 12).load()


def test_target_met_in_round_zero_is_the_plain_reference(cornell):
    from lbf.datagen.renderer import render_reference, render_reference_converged

    plain = render_reference(cornell, 64, 5, pass_spp=32, progress=False)
    conv = render_reference_converged(cornell, 64, 5, target=10.0, max_spp=1024, pass_spp=32)
    assert conv.spp == 64 and conv.attributes["ref_rounds"] == 1
    assert np.array_equal(conv.mean, plain.mean) and np.array_equal(conv.var, plain.var)


def test_rounds_until_the_cap_and_recorded_error(cornell):
    from lbf.datagen.renderer import render_reference, render_reference_converged

    conv = render_reference_converged(cornell, 16, 5, target=1e-6, max_spp=200, pass_spp=32)
    a = conv.attributes
    totals = [int(t) for t in a["ref_round_spp"].split()]
    assert conv.spp == 200 == totals[-1] and totals[0] == 16 and a["ref_rounds"] == len(totals) > 2
    assert all(b > t for t, b in zip(totals, totals[1:]))
    err = relative_std_error(conv.mean, conv.var, 0.01)
    assert a["ref_rel_error_mean"] == pytest.approx(float(err.mean()), rel=1e-4)
    assert a["ref_rel_error_max"] == pytest.approx(float(err.max()), rel=1e-4)
    # more samples than a 16-spp reference: lower error; and a different image (new seeds in later rounds)
    first = render_reference(cornell, 16, 5, pass_spp=32, progress=False)
    assert a["ref_rel_error_mean"] < float(relative_std_error(first.mean, first.var, 0.01).mean())
    assert not np.array_equal(first.mean, conv.mean)
    # unbiased: the converged mean agrees with an independent reference within its error
    other = render_reference(cornell, 512, 99, pass_spp=128, progress=False)
    z = (conv.mean - other.mean) / np.sqrt(conv.var + other.var + 1e-12)
    assert np.mean(z * z) < 2.0


def test_bad_converged_arguments(cornell):
    from lbf.datagen.renderer import render_reference_converged

    with pytest.raises(ValueError, match="start_spp"):
        render_reference_converged(cornell, 64, 1, target=0.01, max_spp=32)
    with pytest.raises(ValueError, match="target"):
        render_reference_converged(cornell, 16, 1, target=0.0, max_spp=32)


def _cfg(out, **kw):
    from lbf.datagen.datagen import DatagenConfig

    base = dict(out=str(out), scenes=2, spp=(2,), ref_spp=16, res=(16, 12), seed=3, families=("envmap", "thin"),
                samples_spp=(0,), progress=False, ref_target_error=0.08, ref_max_spp=256)
    base.update(kw)
    return DatagenConfig(**base)


def test_datagen_converged_references_manifest_and_resume(tmp_path, mitsuba_variant):
    from lbf import exr
    from lbf.datagen.datagen import generate
    from lbf.dataset import MANIFEST_NAME, load_manifest

    out = tmp_path / "ds"
    assert generate(_cfg(out)).rendered == 4
    m = load_manifest(out)
    for s in m.scenes:
        ref = exr.read_reference(s.reference_path)
        info = s.reference
        assert s.ref_spp == ref.spp == info["spp"] and 16 <= ref.spp <= 256
        err = relative_std_error(ref.mean, ref.var, 0.01)
        assert info["rel_error_mean"] == pytest.approx(float(err.mean()), abs=2e-6)
        assert info["reached"] == (info["rel_error_mean"] <= 0.08)
        assert info["reached"] or ref.spp == 256
        assert info["target"] == 0.08 and info["rounds"] >= 1
    # a rerun keeps every file (the target survives the header's float32)
    assert generate(_cfg(out)).rendered == 0
    # another target is another dataset
    from lbf.config import ConfigMismatch

    with pytest.raises(ConfigMismatch, match="ref_target_error"):
        generate(_cfg(out, ref_target_error=0.05))
    # a manifest from before these fields: resumes with the default fields, and measures the references
    data = json.loads((out / MANIFEST_NAME).read_text())
    for k in ("ref_target_error", "ref_max_spp", "ref_error_epsilon"):
        data["config"].pop(k)
    for s in data["scenes"]:
        s.pop("reference")
    (out / MANIFEST_NAME).write_text(json.dumps(data))
    with pytest.raises(ConfigMismatch):
        generate(_cfg(out))  # old manifests meant "no target"; this folder has one
    old = tmp_path / "old"
    cfg_old = _cfg(old, ref_target_error=0.0, ref_max_spp=16384)  # the defaults old manifests stand for
    generate(cfg_old)
    data = json.loads((old / MANIFEST_NAME).read_text())
    for k in ("ref_target_error", "ref_max_spp", "ref_error_epsilon"):
        data["config"].pop(k)
    for s in data["scenes"]:
        s.pop("reference")
    (old / MANIFEST_NAME).write_text(json.dumps(data))
    assert generate(cfg_old).rendered == 0
    entry = load_manifest(old).scenes[0]
    assert entry.ref_spp == 16 and entry.reference["spp"] == 16 and entry.reference["rel_error_mean"] > 0
    assert "target" not in entry.reference


def test_bad_target_flags(tmp_path):
    from lbf.datagen.datagen import main
    from lbf.errors import UsageError

    with pytest.raises(UsageError, match="--ref-max-spp 8 is below --ref-spp 16"):
        main(["--out", str(tmp_path / "x"), "--ref-spp", "16", "--ref-target-error", "0.01", "--ref-max-spp", "8"])
    with pytest.raises(UsageError, match="--ref-target-error"):
        main(["--out", str(tmp_path / "x"), "--ref-target-error", "-1"])
