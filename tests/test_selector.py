"""lbf-select's learned blend (lbf.filter.selector, lbf train-selector): the features by hand, an untrained
selector equal to the soft minimum, the file's checks, the model's selector found beside it, tiles equal to
untiled, and the training command (a few steps on a synthetic dataset, resumed from its cache)."""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from lbf.filter.selection import SelectionConfig, blend_candidates
from lbf.filter.selector import (Selector, SelectorError, blend_with_selector, feature_names, file_sha256,
                                 load_selector, save_selector, selector_features, selector_path_for)


def _selector(k: int, rng=None, hidden: int = 4, sha: str = "0" * 64, scales=None) -> Selector:
    """A selector for k candidates: zero last layer (the soft minimum) without ``rng``, else random weights."""
    nf = len(feature_names(k))
    if rng is None:
        last = (np.zeros((k, hidden), np.float32), np.zeros(k, np.float32))
        first = (np.ones((hidden, nf), np.float32), np.zeros(hidden, np.float32))
    else:
        first = (rng.normal(size=(hidden, nf)).astype(np.float32), rng.normal(size=hidden).astype(np.float32))
        last = (rng.normal(size=(k, hidden)).astype(np.float32), rng.normal(size=k).astype(np.float32))
    return Selector(scales=tuple(scales or (1.0, 0.5, 2.0, 0.25, 4.0)[:k]), radii=(2, 5, 10), soft_radius=5, tau=0.05,
                    mean=np.zeros(nf, np.float32), std=np.ones(nf, np.float32), base_scale=1.0,
                    layers=(first, last), model_sha256=sha, provenance={"test": True})


def test_features_by_hand():
    h, w = 12, 14
    outputs = np.stack([np.full((h, w, 3), 1.0, np.float32), np.full((h, w, 3), 1.1, np.float32)])
    errors = np.stack([np.full((h, w), 1.0), np.full((h, w), 2.0)])
    inverse_weights = np.full((2, h, w), 0.25, np.float32)
    color_var = np.full((h, w, 3), 0.02, np.float32)
    feats, base = selector_features(outputs, errors, inverse_weights, color_var, 8)
    names = feature_names(2)
    assert feats.shape == (h, w, len(names)) == (h, w, 8) and feats.dtype == np.float32
    den = 1.0 + 0.01
    want = {"sure_diff_r2_c1": 1 / 1.5, "sure_diff_r5_c1": 1 / 1.5, "sure_diff_r10_c1": 1 / 1.5,
            "log_sure_level_r5": math.log10(1.5 + 1e-6), "log_inverse_weight_r2": math.log10(0.25 + 1e-6),
            "log_candidate_diff_c1": math.log10(0.1 ** 2 / den + 1e-8),
            "log_noise_level_r2": math.log10(0.02 / den + 1e-8), "log2_spp": -0.5}
    for i, name in enumerate(names):
        np.testing.assert_allclose(feats[..., i], want[name], rtol=2e-5, err_msg=name)
    np.testing.assert_allclose(base[0], 0.0)
    np.testing.assert_allclose(base[1], -1.0 / (0.05 * 1.5), rtol=1e-6)
    spp_map = np.full((h, w), 32.0, np.float32)
    np.testing.assert_allclose(selector_features(outputs, errors, inverse_weights, color_var, spp_map)[0][..., -1], 1.5)


def _features_numpy(outputs, errors, inverse_weights, color_var, spp, radii=(2, 5, 10), soft_radius=5, tau=0.05):
    """selector_features written as whole-array numpy (the formulation the kernels replaced), the reference."""
    from lbf.features._kernels import box_mean

    def box(a, r):
        return box_mean(np.ascontiguousarray(a, np.float32), int(r))

    k = len(outputs)
    first = np.asarray(outputs[0], np.float32)
    den = first * first + np.float32(0.01)
    feats, base = [], None
    for r in radii:
        e = box(errors, r)
        level = np.maximum(np.abs(e).mean(axis=0), np.float32(1e-12))
        feats += [np.clip((e[j] - e[0]) / level, -5.0, 5.0) for j in range(1, k)]
        if r == soft_radius:
            base = (e.min(axis=0) - e) / (np.float32(tau) * level)
            feats.append(np.log10(level + np.float32(1e-6)))
    feats.append(np.log10(box(inverse_weights[0], 2) + np.float32(1e-6)))
    for j in range(1, k):
        feats.append(np.log10(box(((np.asarray(outputs[j], np.float32) - first) ** 2 / den).mean(axis=2), 2)
                              + np.float32(1e-8)))
    feats.append(np.log10(box((np.asarray(color_var, np.float32) / den).mean(axis=2), 2) + np.float32(1e-8)))
    feats.append(np.broadcast_to(np.log2(np.maximum(np.asarray(spp, np.float32), np.float32(1.0)))
                                 - np.float32(3.5), den.shape[:2]))
    return np.stack(feats, axis=-1).astype(np.float32), base.astype(np.float32)


@pytest.mark.parametrize("k", [2, 5])
def test_features_kernel_equals_the_numpy_formulation(rng, k):
    """The one-pass kernels against whole-array numpy on random candidates (an spp map, one candidate far worse
    in places), float32 rounding apart; the SURE kernel against sure_error, bit for bit after rounding."""
    from lbf.filter.selection import sure_error, sure_errors

    h, w = 23, 31
    outputs = rng.gamma(1.0, 0.5, size=(k, h, w, 3)).astype(np.float32)
    color = rng.gamma(1.0, 0.5, size=(h, w, 3)).astype(np.float32)
    color_var = rng.uniform(0.0, 0.2, size=(h, w, 3)).astype(np.float32)
    inverse_weights = rng.uniform(0.01, 1.0, size=(k, h, w)).astype(np.float32)
    errors = sure_errors(outputs, color, color_var, inverse_weights)
    assert errors.dtype == np.float32 and errors.shape == (k, h, w)
    for j in range(k):  # the same float64 arithmetic, rounded once
        np.testing.assert_array_equal(errors[j], sure_error(outputs[j], color, color_var, inverse_weights[j],
                                                             outputs[0]).astype(np.float32))
    errors[-1, :5] *= 100.0  # a far worse candidate in the first rows
    spp = rng.choice([4.0, 8.0, 16.0], size=(h, w)).astype(np.float32)
    feats, base = selector_features(outputs, errors, inverse_weights, color_var, spp)
    want_feats, want_base = _features_numpy(outputs, errors, inverse_weights, color_var, spp)
    assert feats.shape == want_feats.shape and base.shape == want_base.shape == (k, h, w)
    np.testing.assert_allclose(feats, want_feats, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(base, want_base, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError):
        selector_features(outputs, errors[:, :-1], inverse_weights, color_var, 8)


def test_untrained_selector_is_the_soft_minimum(rng):
    k, h, w = 3, 20, 24
    outputs = rng.uniform(0.1, 2.0, size=(k, h, w, 3)).astype(np.float32)
    errors = rng.uniform(0.0, 1.0, size=(k, h, w))
    inverse_weights = rng.uniform(0.01, 1.0, size=(k, h, w)).astype(np.float32)
    color_var = rng.uniform(0.0, 0.1, size=(h, w, 3)).astype(np.float32)
    soft = blend_candidates(outputs, errors, SelectionConfig(scales=(1.0, 0.5, 2.0), radius=5, tau=0.05))
    learned = blend_with_selector(outputs, errors, inverse_weights, color_var, 8, _selector(k))
    np.testing.assert_allclose(learned, soft, rtol=1e-5, atol=1e-6)
    moved = blend_with_selector(outputs, errors, inverse_weights, color_var, 8, _selector(k, rng))
    assert not np.allclose(moved, soft, rtol=1e-3)
    # a blend: every pixel between its candidates' smallest and largest values
    assert np.all(moved >= outputs.min(axis=0) - 1e-5) and np.all(moved <= outputs.max(axis=0) + 1e-5)


def test_selector_file_round_trip_and_refusals(tmp_path, rng):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not really a model")
    sel = _selector(3, rng, sha=file_sha256(model))
    path = selector_path_for(model)
    assert path.name == "m.selector.json"
    save_selector(path, sel)
    back = load_selector(path, model)
    assert back.scales == sel.scales and back.base_scale == sel.base_scale
    for (w0, b0), (w1, b1) in zip(sel.layers, back.layers):
        np.testing.assert_array_equal(w0, w1)
        np.testing.assert_array_equal(b0, b1)
    good = json.loads(path.read_text())

    def refused(change, match):
        d = json.loads(json.dumps(good))
        change(d)
        bad = tmp_path / "bad.selector.json"
        bad.write_text(json.dumps(d))
        with pytest.raises(SelectorError, match=match):
            load_selector(bad)

    refused(lambda d: d.update(format="something"), "not an lbf selector")
    refused(lambda d: d.update(version=99), "version 99")
    refused(lambda d: d.update(feature_names=d["feature_names"][:-1]), "features are not")
    refused(lambda d: d["layers"][0]["bias"].pop(), "layer 0")
    refused(lambda d: (d["layers"][-1]["weight"].pop(), d["layers"][-1]["bias"].pop()), "one logit per scale")
    refused(lambda d: d.update(std=[0.0] * len(d["std"])), "std > 0")
    refused(lambda d: d["layers"][0]["weight"][0].__setitem__(0, float("nan")), "non-finite")
    refused(lambda d: d.pop("mean"), "malformed")
    (tmp_path / "broken.selector.json").write_text("{")
    with pytest.raises(SelectorError, match="not valid JSON"):
        load_selector(tmp_path / "broken.selector.json")
    with pytest.raises(SelectorError, match="no such selector"):
        load_selector(tmp_path / "missing.selector.json")
    model.write_bytes(b"another model")
    with pytest.raises(SelectorError, match="another model"):
        load_selector(path, model)


def _model_with_selector(tmp_path, rng, k=3):
    from lbf.inference.method import DEFAULT_MODEL

    model = tmp_path / "m.onnx"
    shutil.copyfile(DEFAULT_MODEL, model)
    save_selector(selector_path_for(model), _selector(k, rng, hidden=6, sha=file_sha256(model)))
    return model


def test_lbf_select_finds_the_models_selector_and_tiles_equal_untiled(tmp_path, rng):
    from lbf.inference.method import LBFDenoiser, SelectingLBFDenoiser
    from lbf.synthetic import synthetic_buffers

    model = _model_with_selector(tmp_path, rng)
    bufs, _ = synthetic_buffers(40, 52, 8, seed=5)
    learned = SelectingLBFDenoiser(model=model, tile=0)
    assert learned.selector is not None and learned.selection.scales == (1.0, 0.5, 2.0)
    assert learned.halo == LBFDenoiser(model=model, tile=0).halo + 10
    whole = learned.denoise(bufs)
    assert whole.shape == (40, 52, 3) and whole.dtype == np.float32 and np.isfinite(whole).all()
    soft = SelectingLBFDenoiser(model=model, tile=0, selector="softmin")
    assert soft.selector is None and not np.array_equal(soft.denoise(bufs), whole)
    np.testing.assert_array_equal(SelectingLBFDenoiser(model=model, tile=16).denoise(bufs), whole)
    # the soft minimum's own settings, given, mean the soft minimum; against an explicit selector, a clash
    assert SelectingLBFDenoiser(model=model, tile=0, scales=(1.0, 0.5)).selector is None
    assert SelectingLBFDenoiser(model=model, tile=0, estimate="cross").selector is None
    from lbf.inference.onnx_model import ModelError

    with pytest.raises(ModelError, match="trained with"):
        SelectingLBFDenoiser(model=model, tile=0, selector=selector_path_for(model), scales=(1.0, 0.5))
    with pytest.raises(ModelError, match="cross"):
        SelectingLBFDenoiser(model=model, tile=0, selector=selector_path_for(model), estimate="cross")
    onnx = pytest.importorskip("onnx")
    other = tmp_path / "other.onnx"
    proto = onnx.load(str(model))
    proto.doc_string = proto.doc_string + " (a copy)"  # the same network in another file: another SHA-256
    onnx.save(proto, str(other))
    with pytest.raises(ModelError, match="another model"):
        SelectingLBFDenoiser(model=other, tile=0, selector=selector_path_for(model))


def test_train_selector_command_learns_and_resumes(tmp_path, capsys, torch_module):
    from lbf.cli import main
    from lbf.synthetic import write_synthetic_dataset
    from lbf.inference.method import DEFAULT_MODEL

    data = tmp_path / "data"
    write_synthetic_dataset(data, scenes=3, size=28, spp_levels=(4, 8))
    run = tmp_path / "run"
    argv = ["train-selector", "--data", str(data), "--out", str(run), "--spp", "4", "8", "--scales", "1", "0.5", "2",
            "--hidden", "8", "--steps", "40", "--batch", "3", "--lr", "0.01", "--border", "2", "--no-progress"]
    assert main(argv) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["train_images"] == 6
    # from the soft minimum (its zero last layer), training made the blend better on its own images
    assert all(0 < m["vs_softmin"] < 1 for m in metrics["train"].values()), metrics["train"]
    sel = load_selector(run / "selector.json", DEFAULT_MODEL)
    assert sel.scales == (1.0, 0.5, 2.0) and [w.shape for w, _ in sel.layers] == [(8, 12), (3, 8)]
    cached = sorted((run / "cache").glob("*/train/*.npz"))
    assert len(cached) == 6
    stamps = [p.stat().st_mtime_ns for p in cached]
    cached[0].unlink()  # an interrupted cache: the missing image is recomputed, the others reused
    assert main(argv) == 0
    assert [p.stat().st_mtime_ns for p in cached[1:]] == stamps[1:] and cached[0].is_file()
    capsys.readouterr()
    assert main(argv[:-1] + ["--hidden", "4", "--no-progress"]) == 2  # another config in the same run folder
    assert "hidden" in capsys.readouterr().err


def test_shipped_selector_tiles_equal_untiled():
    from lbf.inference.method import SelectingLBFDenoiser
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(36, 44, 8, seed=3)
    method = SelectingLBFDenoiser(tile=0)
    assert method.selector is not None and len(method.selection.scales) == len(method.selector.scales)
    whole = method.denoise(bufs)
    assert np.isfinite(whole).all()
    np.testing.assert_array_equal(SelectingLBFDenoiser(tile=16).denoise(bufs), whole)


def test_denoise_command_defaults_to_lbf_select_and_says_when_a_model_has_no_selector(tmp_path, capsys):
    from lbf import exr
    from lbf.cli import main
    from lbf.inference.method import DEFAULT_MODEL, SelectingLBFDenoiser
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(32, 36, 8, seed=6)
    src = tmp_path / "in.exr"
    exr.write_buffers(src, bufs)
    assert main(["denoise", str(src), "-o", str(tmp_path / "a.exr")]) == 0  # no --method: lbf-select
    assert "no selector" not in capsys.readouterr().err  # the shipped model has its selector
    np.testing.assert_array_equal(exr.read_rgb(tmp_path / "a.exr"),
                                  SelectingLBFDenoiser(tile=0).denoise(exr.read_buffers(src)))
    bare = tmp_path / "bare.onnx"
    shutil.copyfile(DEFAULT_MODEL, bare)  # the same network without a selector beside it
    assert main(["denoise", str(src), "-o", str(tmp_path / "b.exr"), "--model", str(bare)]) == 0
    err = capsys.readouterr().err
    assert "no selector beside" in err and "lbf train-selector" in err
    np.testing.assert_array_equal(exr.read_rgb(tmp_path / "b.exr"),
                                  SelectingLBFDenoiser(model=bare, tile=0, selector="softmin").denoise(
                                      exr.read_buffers(src)))
