"""ONNX export of LBFNet and its torch-free loader (export/onnx_export.py, lbf/inference/onnx_model.py)."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from lbf import channels as ch
from lbf.config import config_to_dict
from lbf.inference import onnx_model as om

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from lbf.cli import main as lbf_main  # noqa: E402
from lbf.export.onnx_export import export_checkpoint, validate_checkpoint  # noqa: E402
from lbf.filter.config import FilterConfig  # noqa: E402
from lbf.model import LBFNet  # noqa: E402
from lbf.train.checkpoint import CheckpointError  # noqa: E402

TRAIN_CONFIG = {"lr": 0.01, "epochs": 3, "radius": 27, "variant": "bilateral"}


def make_checkpoint(seed: int = 0, variant: str = "bilateral", hidden=(10,)) -> tuple[dict, LBFNet]:
    """A checkpoint as training writes it, around a seeded random net with non-trivial standardisation."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    config = FilterConfig(variant=variant)
    net = LBFNet(hidden=hidden, n_outputs=config.num_theta, feature_mean=rng.normal(size=36) * 3,
                 feature_std=rng.uniform(0.05, 5.0, size=36))
    with torch.no_grad():  # a fresh net's outputs barely vary: widen them so the test sees the whole graph
        net.output.weight.normal_(0.0, 2.0)
    ckpt = {**net.to_checkpoint(), "filter_config": config_to_dict(config),
            "feature_names": list(ch.SECONDARY_FEATURE_NAMES), "theta_names": list(config.theta_names),
            "train_config": dict(TRAIN_CONFIG, variant=variant)}
    return ckpt, net


def _torch_theta(net: LBFNet, raw: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        out = net.eval()(torch.from_numpy(raw.reshape(-1, 36)))
    return out.numpy().reshape(*raw.shape[:2], -1)


@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
def test_onnxruntime_matches_torch_at_dynamic_sizes(tmp_path, rng, variant):
    ckpt, net = make_checkpoint(1, variant)
    path = tmp_path / "m.onnx"
    export_checkpoint(ckpt, path)
    model = om.ThetaModel(path, threads=1)
    assert model.num_theta == (6 if variant == "bilateral" else 7)
    assert model.filter_config.variant == variant
    mean, std = net.feature_mean.numpy(), net.feature_std.numpy()
    for h, w in ((5, 7), (33, 19), (1, 64)):  # none of them the 8x8 size used while exporting
        raw = (mean + 3.0 * std * rng.standard_normal((h, w, 36))).astype(np.float32)
        got = model.predict(raw)
        want = _torch_theta(net, raw)
        assert got.shape == (h, w, model.num_theta) and got.dtype == np.float32
        rel = np.abs(got - want) / np.maximum(np.abs(want), 1e-6)
        assert rel.max() < 1e-5
        assert want.std() > 0.05  # the outputs really vary: the comparison is not of constants


def test_feature_constant_in_training_exports_accurately(tmp_path, rng):
    """A feature constant over the training images (std 0, here a large mean) is left out of the folded first
    layer: onnxruntime matches torch to float32 accuracy, also where that feature takes other values. Folding
    its 1/(0 + 1e-6) into the weights cost 3e-3 relative on a model trained at one spp."""
    ckpt, net = make_checkpoint(4)
    mean, std = net.feature_mean.numpy().copy(), net.feature_std.numpy().copy()
    mean[30], std[30] = 0.25, 0.0
    net.set_standardisation(mean, std)
    with torch.no_grad():
        net.hidden_layers[0].weight[:, 30] = 0.15
    ckpt = {**ckpt, **net.to_checkpoint()}
    path = tmp_path / "m.onnx"
    export_checkpoint(ckpt, path)
    raw = (mean + 2.0 * std * rng.standard_normal((9, 10, 36))).astype(np.float32)
    raw[..., 30] = rng.choice([0.25, 0.125, 1 / 32], size=(9, 10))
    got = om.ThetaModel(path, threads=1).predict(raw)
    want = _torch_theta(net, raw)
    assert (np.abs(got - want) / np.maximum(np.abs(want), 1e-6)).max() < 1e-5
    raw[..., 30] = 0.25  # the feature's value does not matter
    np.testing.assert_array_equal(om.ThetaModel(path, threads=1).predict(raw), got)


def test_theta_floor_is_exported(tmp_path, rng):
    """A net trained with a colour-weight floor exports it: onnxruntime matches torch and never goes below it."""
    ckpt, net = make_checkpoint(5, "bilateral_color")
    floored = LBFNet(n_outputs=7, theta_floor=[0.0] * 6 + [0.3])
    state = net.state_dict()
    floored.load_state_dict(state)
    ckpt = {**ckpt, **floored.to_checkpoint()}
    path = tmp_path / "m.onnx"
    export_checkpoint(ckpt, path)
    mean, std = floored.feature_mean.numpy(), floored.feature_std.numpy()
    raw = (mean + 3.0 * std * rng.standard_normal((13, 11, 36))).astype(np.float32)
    got = om.ThetaModel(path, threads=1).predict(raw)
    want = _torch_theta(floored, raw)
    assert (np.abs(got - want) / np.maximum(np.abs(want), 1e-6)).max() < 1e-5
    assert got[..., 6].min() >= np.float32(0.3)
    np.testing.assert_allclose(want - _torch_theta(net, raw), np.broadcast_to([0] * 6 + [0.3], want.shape),
                               atol=1e-6)


def test_banded_prediction_equals_one_pass(tmp_path, rng):
    ckpt, _ = make_checkpoint(2)
    export_checkpoint(ckpt, tmp_path / "m.onnx")
    model = om.ThetaModel(tmp_path / "m.onnx", threads=1)
    raw = rng.standard_normal((13, 11, 36)).astype(np.float32)
    np.testing.assert_array_equal(model.predict(raw, max_pixels=22), model.predict(raw))


def test_standardisation_folded_and_metadata(tmp_path):
    ckpt, _ = make_checkpoint(3)
    path = tmp_path / "m.onnx"
    export_checkpoint(ckpt, path, opset=18)
    proto = onnx.load(str(path))
    ops = {n.op_type for n in proto.graph.node}
    assert "Conv" in ops and not ops & {"Sub", "Div", "Gemm", "MatMul"}  # no separate standardisation step
    meta = {p.key: p.value for p in proto.metadata_props}
    assert json.loads(meta[om.KEY_FEATURES]) == list(ch.SECONDARY_FEATURE_NAMES)
    assert json.loads(meta[om.KEY_THETA]) == list(ch.THETA_NAMES)
    assert json.loads(meta[om.KEY_FILTER])["radius"] == 27
    digest = hashlib.sha256(json.dumps(ckpt["train_config"], sort_keys=True, separators=(",", ":")).encode())
    assert meta[om.KEY_TRAIN_DIGEST] == digest.hexdigest()
    assert meta[om.KEY_OPSET] == "18" and proto.opset_import[0].version == 18
    info = om.ThetaModel(path).info
    assert info.filter_config == FilterConfig() and info.opset == 18


def test_refuses_checkpoint_with_other_feature_list():
    ckpt, _ = make_checkpoint(4)
    names = list(ch.SECONDARY_FEATURE_NAMES)
    names[7], names[8] = names[8], names[7]
    ckpt["feature_names"] = names
    with pytest.raises(CheckpointError, match="different secondary-feature list.*index 7"):
        validate_checkpoint(ckpt)
    ckpt["feature_names"] = names[:35]
    with pytest.raises(CheckpointError, match="35 names, this code has 36"):
        validate_checkpoint(ckpt)


def test_refuses_checkpoint_whose_outputs_do_not_fit_the_filter():
    ckpt, _ = make_checkpoint(5)  # 6 outputs
    ckpt["filter_config"] = config_to_dict(FilterConfig(variant="nlm"))
    ckpt.pop("theta_names")
    with pytest.raises(CheckpointError, match="predicts 6 parameters.*needs 7"):
        validate_checkpoint(ckpt)


def _rewrite_metadata(src, dst, **changes):
    proto = onnx.load(str(src))
    for p in proto.metadata_props:
        if p.key in changes:
            p.value = changes[p.key]
    onnx.save(proto, str(dst))


def test_loader_refuses_mismatched_models(tmp_path):
    ckpt, _ = make_checkpoint(6)
    good = tmp_path / "good.onnx"
    export_checkpoint(ckpt, good)
    names = list(ch.SECONDARY_FEATURE_NAMES)
    names[0] = "mad_noise.albedo"
    _rewrite_metadata(good, tmp_path / "feat.onnx", **{om.KEY_FEATURES: json.dumps(names)})
    with pytest.raises(om.ModelError, match="different secondary-feature list.*index 0"):
        om.ThetaModel(tmp_path / "feat.onnx")
    _rewrite_metadata(good, tmp_path / "theta.onnx", **{om.KEY_THETA: json.dumps(list(ch.THETA_NAMES[:5]))})
    with pytest.raises(om.ModelError, match="predicts 5 filter parameters"):
        om.ThetaModel(tmp_path / "theta.onnx")
    _rewrite_metadata(good, tmp_path / "cfg.onnx", **{om.KEY_FILTER: json.dumps({"radius": 27, "sigma": 3})})
    with pytest.raises(om.ModelError, match="filter config"):
        om.ThetaModel(tmp_path / "cfg.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a protobuf at all")
    with pytest.raises(om.ModelError, match="not a readable ONNX model"):
        om.ThetaModel(tmp_path / "junk.onnx")
    with pytest.raises(om.ModelError, match="no such model"):
        om.ThetaModel(tmp_path / "absent.onnx")


def test_export_cli(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    best, _ = make_checkpoint(7)
    last, last_net = make_checkpoint(8)
    torch.save(best, run / "checkpoints" / "best.pt")
    torch.save(last, run / "checkpoints" / "last.pt")
    out = tmp_path / "m.onnx"
    assert lbf_main(["export", str(run), "--out", str(out), "--checkpoint", "last"]) == 0
    assert "max relative error" in capsys.readouterr().err
    raw = np.random.default_rng(0).standard_normal((4, 4, 36)).astype(np.float32)
    np.testing.assert_allclose(om.ThetaModel(out).predict(raw), _torch_theta(last_net, raw), rtol=1e-5)
    # an existing output is kept unless --force
    assert lbf_main(["export", str(run), "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert lbf_main(["export", str(run), "--out", str(out), "--force"]) == 0
    assert lbf_main(["export", str(tmp_path / "nope"), "--out", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err
    assert "no such run" in err and "Traceback" not in err
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    assert lbf_main(["export", str(tmp_path / "bad.pt"), "--out", str(tmp_path / "y.onnx")]) == 2
    assert "not a readable torch checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "y.onnx").exists()


def test_prediction_does_not_depend_on_the_crop(tmp_path, rng):
    """Crops starting at multiples of COLUMN_ALIGN give bit-identical theta (what exact tiling relies on)."""
    ckpt, _ = make_checkpoint(9)
    export_checkpoint(ckpt, tmp_path / "m.onnx")
    model = om.ThetaModel(tmp_path / "m.onnx")
    raw = rng.standard_normal((90, 200, 36)).astype(np.float32)
    full = model.predict(raw)
    a = om.COLUMN_ALIGN
    for y0, y1, x0, x1 in ((0, 90, 0, 200), (7, 61, a, 173), (30, 31, 2 * a, 2 * a + 9), (1, 90, 0, 77)):
        np.testing.assert_array_equal(model.predict(raw[y0:y1, x0:x1], max_pixels=5000), full[y0:y1, x0:x1])
