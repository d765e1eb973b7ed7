"""python -m lbf.datagen.report: per-family convergence read off a manifest."""
from __future__ import annotations

import pytest

from lbf.datagen.report import family_rows, markdown
from lbf.dataset import Manifest, SceneEntry


def _entry(i, family, spp, mean, worst, reached, seconds):
    return SceneEntry(id=f"{i:04d}_{family}", family=family, seed=i, spp=[4], ref_spp=spp,
                      timings={"reference": seconds},
                      reference={"spp": spp, "rel_error_mean": mean, "rel_error_p95": mean, "rel_error_max": worst,
                                 "reached": reached, "target": 0.01})


def test_family_rows_by_hand(tmp_path):
    m = Manifest(tmp_path, [_entry(0, "glass", 4096, 0.06, 0.2, False, 500.0),
                            _entry(1, "dof", 1408, 0.009, 0.05, True, 40.0),
                            _entry(2, "glass", 2048, 0.008, 0.1, True, 100.0)])
    rows = {r["family"]: r for r in family_rows(m)}
    g = rows["glass"]
    assert g["scenes"] == 2 and (g["spp_min"], g["spp_mean"], g["spp_max"]) == (2048, 3072, 4096)
    assert g["err_mean"] == pytest.approx(0.034) and g["err_mean_worst"] == 0.06 and g["err_pixel_max"] == 0.2
    assert g["reached"] == (1, 2) and g["seconds"] == 300.0
    a = rows["all"]
    assert a["scenes"] == 3 and a["reached"] == (2, 3) and a["spp_mean"] == pytest.approx(7552 / 3)
    text = markdown(family_rows(m))
    assert "| glass | 2 | 2048 / 3072 / 4096 | 3.40 % | 6.00 % | 20 % | 1/2 | 300 |" in text
