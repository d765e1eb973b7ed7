"""The built-in default model (lbf/models/default.onnx) matches the code it runs with."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lbf import channels as ch

MODELS = Path(__file__).resolve().parent.parent / "lbf" / "models"


@pytest.fixture
def shipped():
    if not (MODELS / "default.onnx").exists():
        pytest.fail("lbf/models/default.onnx is missing: ship one with scripts/ship_model.py")
    return json.loads((MODELS / "default.json").read_text())


def test_metadata_matches_code(shipped):
    from lbf.inference.onnx_model import ThetaModel

    model = ThetaModel(MODELS / "default.onnx")
    from lbf.filter.config import FilterConfig

    # the ONNX metadata and default.json describe the same filter (fields added since then default to what
    # their absence meant)
    assert model.filter_config == FilterConfig(**shipped["filter_config"])
    assert model.num_theta == model.filter_config.num_theta and model.filter_config.theta_names[:6] == ch.THETA_NAMES
    theta = model.predict(np.zeros((4, 5, len(ch.SECONDARY_FEATURE_NAMES)), np.float32))
    assert theta.shape == (4, 5, model.num_theta) and (theta > 0).all()
    if model.filter_config.variant == "bilateral_color":  # the colour weight's floor is part of the graph
        floor = shipped["train_config"].get("color_weight_floor", 0.0)
        assert (theta[..., 6] >= np.float32(floor)).all()


def test_feature_code_unchanged_since_training(shipped):
    """The features the model was trained on are the features the code computes now."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("ship_model", MODELS.parent.parent / "scripts" / "ship_model.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ship_model"] = mod
    spec.loader.exec_module(mod)
    now = np.array(mod.feature_fingerprint())
    then = np.array(shipped["feature_fingerprint"])
    np.testing.assert_allclose(now, then, rtol=1e-4, atol=1e-7,
                               err_msg="feature extraction changed since the shipped model was trained: retrain")


def test_set_color_distance_rewrites_a_copy_in_models_dir(shipped, tmp_path):
    """ship_model.py --set-color-distance MODE --models-dir DIR rewrites DIR's pair (the ONNX metadata the
    denoiser reads and default.json's filter config and "changes"), not the installed model."""
    import importlib.util
    import shutil
    import sys

    from lbf.inference.method import LBFDenoiser

    spec = importlib.util.spec_from_file_location("ship_model", MODELS.parent.parent / "scripts" / "ship_model.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ship_model"] = mod
    spec.loader.exec_module(mod)
    for name in ("default.onnx", "default.json"):
        shutil.copy(MODELS / name, tmp_path / name)
    before = (MODELS / "default.onnx").read_bytes()
    assert mod.main(["--set-color-distance", "compressed_local", "--why", "a test",
                     "--models-dir", str(tmp_path)]) == 0
    assert (MODELS / "default.onnx").read_bytes() == before
    assert LBFDenoiser(model=tmp_path / "default.onnx").config.color_distance == "compressed_local"
    info = json.loads((tmp_path / "default.json").read_text())
    assert info["filter_config"]["color_distance"] == "compressed_local"
    assert info["changes"][-1]["color_distance"] == [shipped["filter_config"]["color_distance"], "compressed_local"]
    assert info["changes"][-1]["why"] == "a test"


def test_shipped_selector_belongs_to_the_shipped_model(shipped):
    """lbf-select's learned blend was trained for exactly this model file (a re-shipped model needs a new one:
    lbf train-selector --install) and lbf-select picks it up."""
    from lbf.filter.selector import load_selector, selector_path_for
    from lbf.inference.method import SelectingLBFDenoiser

    path = selector_path_for(MODELS / "default.onnx")
    assert path.is_file(), f"{path} is missing: train one with `lbf train-selector --install`"
    selector = load_selector(path, MODELS / "default.onnx")  # raises if the model's SHA-256 differs
    assert SelectingLBFDenoiser(tile=0).selector.scales == selector.scales
