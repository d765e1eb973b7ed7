"""lbf train: run folder, exact resumption, refused configs, bad data reported by name."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytest.importorskip("torch")

from lbf.synthetic import write_synthetic_dataset  # noqa: E402


def _cfg(data, out, **kw):
    from lbf.train.config import TrainConfig

    base = dict(data=str(data), out=str(out), spp=(4, 8), val_scenes=1, epochs=2, steps_per_epoch=3,
                batch_pixels=64, images_per_batch=2, radius=3, seed=7, progress=False,
                lr_schedule="constant")  # tests of resumption raise --epochs, which stretches a cosine schedule
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_synthetic_dataset(root, scenes=3, size=20, spp_levels=(4, 8))
    return root


def _state(run):
    from lbf.train.checkpoint import load_checkpoint

    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    return ck


def test_run_folder_contents(dataset, tmp_path):
    from lbf.train.loop import train

    run = tmp_path / "run"
    summary = train(_cfg(dataset, run), log=lambda s: None)
    for name in ("config.json", "metrics.csv", "loss.png", "checkpoints/last.pt", "checkpoints/best.pt"):
        assert (run / name).exists(), name
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert all(np.isfinite(float(r["val_relmse"])) for r in rows)
    ck = _state(run)
    assert ck["feature_names"][0].startswith("mad_noise") and len(ck["feature_names"]) == 36
    assert ck["filter_config"]["radius"] == 3
    assert summary["best_val_relmse"] == min(float(r["val_relmse_geo"]) for r in rows)  # --select-by geo
    assert json.loads((run / "config.json").read_text())["radius"] == 3


def test_resume_equals_uninterrupted(dataset, tmp_path):
    import torch

    from lbf.train.loop import train

    straight, split = tmp_path / "straight", tmp_path / "split"
    train(_cfg(dataset, straight, epochs=2), log=lambda s: None)
    train(_cfg(dataset, split, epochs=1), log=lambda s: None)
    logs = []
    train(_cfg(dataset, split, epochs=2), log=logs.append)
    assert any("resuming" in s for s in logs)
    a, b = _state(straight), _state(split)
    for k in a["state_dict"] if "state_dict" in a else []:
        torch.testing.assert_close(a["state_dict"][k], b["state_dict"][k], rtol=0, atol=1e-6)
    assert a["metrics"]["train_loss"] == pytest.approx(b["metrics"]["train_loss"], rel=1e-5)
    rows = list(csv.DictReader(open(split / "metrics.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2]


def test_mismatched_config_refused(dataset, tmp_path):
    from lbf.config import ConfigMismatch
    from lbf.train.loop import train

    run = tmp_path / "run"
    train(_cfg(dataset, run, epochs=1), log=lambda s: None)
    with pytest.raises(ConfigMismatch, match="radius: saved 3, given 4"):
        train(_cfg(dataset, run, epochs=1, radius=4), log=lambda s: None)


def test_bad_data_is_named_and_skipped(tmp_path):
    import OpenEXR

    from lbf.dataset import load_manifest
    from lbf.train.loop import train

    root = tmp_path / "data"
    write_synthetic_dataset(root, scenes=3, size=16, spp_levels=(4, 8))
    man = load_manifest(root)
    bad = man.scenes[0]
    # NaN in one reference, one missing spp level elsewhere
    f = OpenEXR.File(str(bad.reference_path), separate_channels=True)
    planes = {k: np.array(v.pixels) for k, v in f.channels().items()}
    planes["color.mean.R"][2, 3] = np.nan
    hdr = {k: v for k, v in f.header().items() if k not in ("channels", "dataWindow", "displayWindow")}
    OpenEXR.File(hdr, planes).write(str(bad.reference_path))
    man.scenes[1].buffer_path(8).unlink()
    logs = []
    train(_cfg(root, tmp_path / "run", epochs=1, val_scenes=0), log=logs.append)
    skipped = (tmp_path / "run" / "skipped.txt").read_text()
    assert f"{bad.id}" in skipped and "NaN" in skipped
    assert man.scenes[1].id in skipped and "spp0008" in skipped
    assert sum("skipped" in s for s in logs) == 3  # two spp levels of the bad scene + the missing file



def test_nlm_variant_trains_and_exports(dataset, tmp_path):
    """The NL-means-colour variant trains end to end (7 outputs) and its checkpoint says so."""
    from lbf.train.loop import train

    run = tmp_path / "nlm"
    train(_cfg(dataset, run, epochs=1, steps_per_epoch=2, variant="nlm"), log=lambda s: None)
    ck = _state(run)
    assert ck["filter_config"]["variant"] == "nlm"
    assert ck["init_kwargs"]["n_outputs"] == 7 and ck["theta_names"][-1] == "nlm_color"
    assert np.isfinite(ck["metrics"]["val_relmse"])


def test_single_spp_training_ignores_the_constant_sampling_rate_and_exports(dataset, tmp_path):
    """Trained at one spp, the sampling rate is the same for every pixel: the log names it, the net ignores
    it (so an input at another spp gets the same θ), and the export passes its onnxruntime check (it failed
    with 3e-3 relative before, from 1/(0 + 1e-6) folded into the first layer)."""
    import torch

    from lbf.export.onnx_export import export_checkpoint, verify_export
    from lbf.model import LBFNet
    from lbf.train.loop import train

    run, lines = tmp_path / "one_spp", []
    train(_cfg(dataset, run, spp=(4,), epochs=1), log=lines.append)
    assert any("not an input of the network: sampling_rate" in line for line in lines)
    ck = _state(run)
    net = LBFNet.from_checkpoint(ck)
    assert net.constant_features().nonzero().flatten().tolist() == [30]
    raw = torch.rand(5, 36) + net.feature_mean
    other = raw.clone()
    other[:, 30] = 1.0 / 16
    with torch.no_grad():
        assert torch.equal(net(raw), net(other))
    export_checkpoint(ck, tmp_path / "m.onnx")
    assert verify_export(net, tmp_path / "m.onnx") < 1e-5


# --- issue 10: defects of lbf train, each test failed before its fix ----------------------------------------------

def _argv(data, out, **kw):
    """lbf train flags equal to _cfg's settings."""
    opts = {"--spp": ["4", "8"], "--val-scenes": ["1"], "--epochs": ["1"], "--steps-per-epoch": ["3"],
            "--batch-pixels": ["64"], "--images-per-batch": ["2"], "--radius": ["3"], "--seed": ["7"],
            "--lr-schedule": ["constant"]}
    opts.update({k: [str(v)] for k, v in kw.items()})
    argv = ["train", "--data", str(data), "--out", str(out), "--no-progress"]
    for k, v in opts.items():
        argv += [k, *v]
    return argv


def _lbf(argv, capsys):
    from lbf.cli import main

    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.err


@pytest.fixture
def full_disk_on(monkeypatch):
    """full_disk_on('metrics'): the next fsync of a temporary file of RUN/metrics.* fails with ENOSPC (once)."""
    import errno
    import os

    real = os.fsync

    def arm(stem):
        state = {"armed": True}

        def fsync(fd):
            name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
            if state["armed"] and name.startswith(f".{stem}."):
                state["armed"] = False
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(fd)

        monkeypatch.setattr(os, "fsync", fsync)
        return state

    return arm


def test_full_disk_is_one_line_and_resume_keeps_every_metrics_row(dataset, tmp_path, capsys, full_disk_on):
    """Disk full while epoch 1's metrics.csv is written: one line naming it; the resumed run still has row 1."""
    run = tmp_path / "run"
    state = full_disk_on("metrics")
    rc, err = _lbf(_argv(dataset, run), capsys)
    assert not state["armed"], "the fault was never injected"
    assert rc == 2
    assert err.strip() == f"lbf train: error: {run / 'metrics.csv'}: no space left on device"
    assert not list(run.rglob(".*.csv")) and not list(run.rglob(".*.pt"))  # no temporary file left
    rc, err = _lbf(_argv(dataset, run, **{"--epochs": 2}), capsys)
    assert rc == 0, err
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    straight = tmp_path / "straight"
    assert _lbf(_argv(dataset, straight, **{"--epochs": 2}), capsys)[0] == 0
    want = list(csv.DictReader(open(straight / "metrics.csv")))
    assert [r["train_loss"] for r in rows] == [r["train_loss"] for r in want]


def test_full_disk_at_the_checkpoint_names_it(dataset, tmp_path, capsys, full_disk_on):
    run = tmp_path / "run"
    full_disk_on("last")
    rc, err = _lbf(_argv(dataset, run), capsys)
    assert rc == 2 and err.strip() == f"lbf train: error: {run / 'checkpoints' / 'last.pt'}: no space left on device"
    assert not (run / "checkpoints" / "last.pt").exists()
    assert _lbf(_argv(dataset, run), capsys)[0] == 0  # the rerun trains epoch 1 again


def test_truncated_last_checkpoint_is_named(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert _lbf(_argv(dataset, run), capsys)[0] == 0
    last = run / "checkpoints" / "last.pt"
    last.write_bytes(last.read_bytes()[:1000])
    rc, err = _lbf(_argv(dataset, run, **{"--epochs": 2}), capsys)
    assert rc == 2 and "Traceback" not in err
    assert err.startswith(f"lbf train: error: {last}: not a readable torch checkpoint") and err.count("\n") == 1


def test_out_that_is_a_file_is_refused(dataset, tmp_path, capsys):
    out = tmp_path / "run.txt"
    out.write_text("keep me")
    rc, err = _lbf(_argv(dataset, out), capsys)
    assert rc == 2 and "exists and is not a folder" in err and err.count("\n") == 1
    assert out.read_text() == "keep me"


def test_failed_train_writes_no_config(dataset, tmp_path, capsys):
    """A wrong --data leaves nothing behind, so the corrected command (other settings) is not blocked."""
    run = tmp_path / "run"
    rc, err = _lbf(_argv(tmp_path / "no_such_data", run, **{"--radius": 4}), capsys)
    assert rc == 2 and "manifest" in err
    assert not (run / "config.json").exists()
    assert _lbf(_argv(dataset, run), capsys)[0] == 0
    assert json.loads((run / "config.json").read_text())["radius"] == 3


def test_no_usable_images_writes_no_config(tmp_path, capsys):
    from lbf.dataset import load_manifest

    root = tmp_path / "data"
    write_synthetic_dataset(root, scenes=2, size=16, spp_levels=(4,))
    for scene in load_manifest(root).scenes:
        scene.buffer_path(4).unlink()
    run = tmp_path / "run"
    rc, err = _lbf(_argv(root, run, **{"--spp": 4}), capsys)
    assert rc == 2 and "no usable training images" in err
    assert not (run / "config.json").exists()


def test_second_train_on_a_locked_run_folder_is_refused(dataset, tmp_path, capsys):
    import os

    from lbf.fsutil import FolderBusyError, folder_lock
    from lbf.train.loop import LOCK_NAME, train

    run = tmp_path / "run"
    with folder_lock(run, LOCK_NAME, "'lbf train'"):
        with pytest.raises(FolderBusyError, match=f"another 'lbf train' \\(pid {os.getpid()}\\)"):
            train(_cfg(dataset, run, epochs=1), log=lambda s: None)
        assert not (run / "config.json").exists()
    assert not (run / LOCK_NAME).exists()
    train(_cfg(dataset, run, epochs=1), log=lambda s: None)  # free again once the holder is done
    assert not (run / LOCK_NAME).exists()


@pytest.mark.parametrize("flag, value, message", [
    ("--steps-per-epoch", 0, "--steps-per-epoch 0: must be at least 1"),
    ("--val-scenes", 3, "--val-scenes 3: the dataset .* has 3 scene"),
    ("--batch-pixels", 1, "--batch-pixels 1: below --images-per-batch 2"),
    ("--epochs", 0, "--epochs 0: must be at least 1"),
])
def test_impossible_settings_are_errors_not_clamps(dataset, tmp_path, capsys, flag, value, message):
    import re

    run = tmp_path / "run"
    rc, err = _lbf(_argv(dataset, run, **{flag: value}), capsys)
    assert rc == 2 and re.search(message, err), err
    assert not run.exists()


def test_non_finite_loss_stops_the_step_naming_the_images(dataset, tmp_path, monkeypatch):
    import torch

    from lbf.train import loop

    real = loop.relmse_loss
    monkeypatch.setattr(loop, "relmse_loss", lambda p, r, e: real(p, r, e) * torch.tensor(float("nan")))
    run = tmp_path / "run"
    with pytest.raises(loop.NonFiniteTraining, match=r"epoch 1 step 1: loss is nan on the batch of images "
                                                    r"\w+ @ \d spp.*not taken"):
        train_cfg = _cfg(dataset, run, epochs=1)
        loop.train(train_cfg, log=lambda s: None)
    assert not (run / "checkpoints" / "last.pt").exists()


def test_non_finite_gradient_stops_the_step(dataset, tmp_path, monkeypatch):
    import torch

    from lbf.train import loop

    real = loop.relmse_loss
    # sqrt at 0 adds nothing to the loss but a NaN to its gradient
    monkeypatch.setattr(loop, "relmse_loss", lambda p, r, e: real(p, r, e) + torch.sqrt(p * 0.0).sum())
    stepped = []
    monkeypatch.setattr(torch.optim.Adam, "step", lambda self, *a, **k: stepped.append(1))
    with pytest.raises(loop.NonFiniteTraining, match="gradient norm is nan .* @ 4 spp|gradient norm is nan"):
        loop.train(_cfg(dataset, tmp_path / "run", epochs=1), log=lambda s: None)
    assert stepped == []  # the optimiser never saw the NaN gradient


def test_gradient_clipping_is_counted_and_logged(dataset, tmp_path):
    from lbf.train.loop import train

    logs = []
    train(_cfg(dataset, tmp_path / "tight", epochs=1, grad_clip=1e-9), log=logs.append)
    row = next(csv.DictReader(open(tmp_path / "tight" / "metrics.csv")))
    assert int(row["clipped_steps"]) == 3 and float(row["grad_norm_max"]) > 1e-9
    assert any("gradient clipped on 3/3 steps" in s for s in logs)
    train(_cfg(dataset, tmp_path / "off", epochs=1, grad_clip=0.0), log=logs.append)
    row = next(csv.DictReader(open(tmp_path / "off" / "metrics.csv")))
    assert int(row["clipped_steps"]) == 0


def test_checkpoints_are_plain_data(dataset, tmp_path):
    """last.pt loads with torch.load(weights_only=True); a pickled class is refused naming the file."""
    import torch

    from lbf.train.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint
    from lbf.train.loop import train

    run = tmp_path / "run"
    train(_cfg(dataset, run, epochs=1), log=lambda s: None)
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ck["format"] == CHECKPOINT_FORMAT and [r["epoch"] for r in ck["metrics_history"]] == [1]
    evil = tmp_path / "evil.pt"
    torch.save({"x": _Foreign()}, evil)
    with pytest.raises(CheckpointError, match="evil.pt: holds pickled objects other than plain data"):
        load_checkpoint(evil)


class _Foreign:
    pass


def test_old_format_checkpoint_resumes_with_its_csv_rows(dataset, tmp_path):
    """A format-1 run (no metrics_history) resumes, its rows read back from metrics.csv; without
    training state it is refused naming the file."""
    import torch

    from lbf.train.checkpoint import CheckpointError
    from lbf.train.loop import train

    run = tmp_path / "run"
    train(_cfg(dataset, run, epochs=1), log=lambda s: None)
    last = run / "checkpoints" / "last.pt"
    ck = torch.load(last, weights_only=True)
    del ck["format"], ck["metrics_history"]
    torch.save(ck, last)
    before = next(csv.DictReader(open(run / "metrics.csv")))
    train(_cfg(dataset, run, epochs=2), log=lambda s: None)
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2] and float(rows[0]["train_loss"]) == float(before["train_loss"])
    ck = torch.load(last, weights_only=True)
    del ck["training_state"]
    torch.save(ck, last)
    with pytest.raises(CheckpointError, match="last.pt: cannot resume from it .*lacks training_state"):
        train(_cfg(dataset, run, epochs=3), log=lambda s: None)


# --- --ref-noise-weight: pixels whose reference is still noisy ---------------------------------------------------

def test_reference_weights_by_hand():
    from lbf.errors import UsageError
    from lbf.train.data import reference_weights

    ref = np.ones((1, 3, 3), np.float32)
    # relative standard errors (eps 0): 0.01, 0.04, 0.2
    var = np.array([[[1e-4] * 3, [1.6e-3] * 3, [4e-2] * 3]], np.float32)
    assert reference_weights(ref, var, "none", 0.05, 0.0) is None
    mask = reference_weights(ref, var, "mask", 0.05, 0.0)
    assert mask.dtype == np.float32 and mask.tolist() == [[1.0, 1.0, 0.0]]
    soft = reference_weights(ref, var, "soft", 0.05, 0.0)
    assert soft[0] == pytest.approx([1 / 1.04, 1 / 1.64, 1 / 17], rel=1e-5)
    assert reference_weights(ref, None, "mask", 0.05, 0.0).tolist() == [[1.0, 1.0, 1.0]]
    with pytest.raises(UsageError, match="--ref-noise-weight"):
        reference_weights(ref, var, "hard", 0.05, 0.0)


def test_weighted_loss_and_bank_weights():
    import torch

    from lbf.filter.config import FilterConfig
    from lbf.filter_inputs import FilterInputs
    from lbf.train.data import TrainingImage
    from lbf.train.loop import _ImageBank, relmse_loss, weighted_relmse_loss

    pred, ref = torch.tensor([[1.0, 1.0, 1.0], [3.0, 3.0, 3.0]]), torch.ones(2, 3)
    eps = 0.0
    assert float(weighted_relmse_loss(pred, ref, eps, torch.tensor([1.0, 1.0]))) == pytest.approx(
        float(relmse_loss(pred, ref, eps)))
    assert float(weighted_relmse_loss(pred, ref, eps, torch.tensor([2.0, 0.0]))) == 0.0
    # pixel 2: (3-1)^2 = 4 per channel, weight 0.5; mean over 2 pixels x 3 channels: 6 / 6
    assert float(weighted_relmse_loss(pred, ref, eps, torch.tensor([0.0, 0.5]))) == pytest.approx(1.0)

    z = lambda c: np.zeros((8, 8, c), np.float32)  # noqa: E731  (hand-made inputs; only the weights matter here)
    inputs = FilterInputs(z(3) + 0.5, z(3) + 0.01, z(13), z(13), z(36), 4)
    var = z(3)
    var[:2] = 1e6  # the top two rows: a hopeless reference
    img = TrainingImage("a", "f", 4, inputs, z(3) + 0.5, var)
    # image_weight none: these hand-made inputs are for the pixel weights (and "d" is no folder to cache in)
    cfg = _cfg("d", "o", ref_noise_weight="mask", ref_noise_target=0.05, image_weight="none")
    bank = _ImageBank([img], FilterConfig(radius=3), cfg)
    w = bank.weights[0].numpy().reshape(8, 8)
    assert (w[:2] == 0).all() and np.allclose(w[2:], 64 / 48)  # mean 1 over the image
    assert _ImageBank([img], FilterConfig(radius=3), _cfg("d", "o", image_weight="none")).weights is None


@pytest.mark.slow  # three tiny trainings: ~50 s on the loaded 2-core machine
def test_masked_training_runs_and_differs(dataset, tmp_path):
    from lbf import exr
    from lbf.dataset import load_manifest
    from lbf.train.loop import train

    data = tmp_path / "data"
    import shutil

    shutil.copytree(dataset, data, ignore=shutil.ignore_patterns(".lbf_cache"))
    for s in load_manifest(data).scenes:  # half of each reference noisy
        ref = exr.read_reference(s.reference_path)
        var = ref.var.copy()
        var[: var.shape[0] // 2] = 1.0
        exr.write_reference(s.reference_path, type(ref)(ref.mean, var, ref.spp, ref.attributes))
    plain = train(_cfg(data, tmp_path / "plain"), log=lambda m: None)
    masked = train(_cfg(data, tmp_path / "masked", ref_noise_weight="mask"), log=lambda m: None)
    soft = train(_cfg(data, tmp_path / "soft", ref_noise_weight="soft"), log=lambda m: None)
    losses = [r["metrics"]["train_loss"] for r in (plain, masked, soft)]
    assert all(np.isfinite(losses)) and len(set(losses)) == 3


# --- issue 12: training options (per-pixel colour weight, cosine schedule, image weights, family filter) -----------

def test_color_weight_variant_trains_and_starts_at_lambda(dataset, tmp_path):
    """bilateral_color: 7 outputs, the 7th (θ_colour) starts at 1 (the constant λ of the bilateral filter)."""
    import torch

    from lbf.model import LBFNet
    from lbf.train.loop import train

    run = tmp_path / "cw"
    train(_cfg(dataset, run, epochs=1, steps_per_epoch=2, variant="bilateral_color"), log=lambda s: None)
    ck = _state(run)
    assert ck["filter_config"]["variant"] == "bilateral_color"
    assert ck["init_kwargs"]["n_outputs"] == 7 and ck["theta_names"][-1] == "color_weight"
    assert np.isfinite(ck["metrics"]["val_relmse"])
    torch.manual_seed(0)
    with torch.no_grad():  # output weights start small: θ ≈ its typical value (±~5 %) for any input
        fresh = LBFNet(n_outputs=7, extra_theta="color_weight")
        fresh.output.weight.zero_()
        assert fresh(torch.zeros(3, 36))[:, 6].numpy() == pytest.approx(1.0, rel=1e-5)
        nlm = LBFNet(n_outputs=7)
        nlm.output.weight.zero_()
        assert nlm(torch.zeros(1, 36))[0, 6].item() == pytest.approx(0.5, rel=1e-5)  # the nlm default


def test_color_weight_floor_trains_into_the_checkpoint_and_only_with_the_weight(dataset, tmp_path):
    """--color-weight-floor F: the net's 7th output is F + softplus (stored in the checkpoint's init_kwargs, so
    the export and a resumed run rebuild it); a variant without a learned colour weight builds no floor."""
    from lbf.errors import UsageError
    from lbf.train.loop import train

    run = tmp_path / "floor"
    train(_cfg(dataset, run, epochs=1, steps_per_epoch=2, variant="bilateral_color", color_weight_floor=0.2),
          log=lambda s: None)
    ck = _state(run)
    assert ck["init_kwargs"]["theta_floor"] == [0.0] * 6 + [0.2]
    train(_cfg(dataset, tmp_path / "x", epochs=1, steps_per_epoch=2, variant="bilateral", color_weight_floor=0.2),
          log=lambda s: None)
    ck = _state(tmp_path / "x")
    assert "theta_floor" not in ck["init_kwargs"] and ck["init_kwargs"]["n_outputs"] == 6
    with pytest.raises(UsageError, match="--color-weight-floor -1"):
        _cfg(dataset, tmp_path / "y", variant="bilateral_color", color_weight_floor=-1.0).validate()


def test_color_guard_reaches_the_filter_config_and_is_refused_without_the_weight(dataset, tmp_path):
    """--color-guard-radius R / --color-guard-threshold T go into the run's FilterConfig (so the exported model
    and lbf denoise guard the same way); a variant without a learned colour weight gets no guard."""
    from lbf.errors import UsageError
    from lbf.train.loop import filter_config_of

    fcfg = filter_config_of(_cfg(dataset, tmp_path / "g", variant="bilateral_color", color_guard_radius=6,
                                 color_guard_threshold=0.3))
    assert (fcfg.color_guard_radius, fcfg.color_guard_threshold) == (6, 0.3)
    assert filter_config_of(_cfg(dataset, tmp_path / "h")).color_guard_radius == 6  # the recipe's
    assert filter_config_of(_cfg(dataset, tmp_path / "i", variant="bilateral")).color_guard_radius == 0
    assert filter_config_of(_cfg(dataset, tmp_path / "j", variant="nlm")).color_guard_radius == 0
    with pytest.raises(UsageError, match="--color-guard-threshold 1.5"):
        _cfg(dataset, tmp_path / "y", variant="bilateral_color", color_guard_radius=6,
             color_guard_threshold=1.5).validate()


def test_cosine_learning_rate_by_hand():
    import math

    from lbf.train.config import TrainConfig
    from lbf.train.loop import learning_rate

    c = TrainConfig(epochs=2, steps_per_epoch=3, lr=0.1, lr_schedule="cosine", lr_min_factor=0.2)
    got = [learning_rate(c, e, s) for e in (1, 2) for s in range(3)]
    want = [0.1 * (0.2 + 0.8 * 0.5 * (1 + math.cos(math.pi * k / 5))) for k in range(6)]
    assert got == pytest.approx(want)
    assert got[0] == pytest.approx(0.1) and got[-1] == pytest.approx(0.02)
    assert learning_rate(TrainConfig(lr=0.03, lr_schedule="constant"), 5, 7) == 0.03


def test_cosine_schedule_reaches_the_optimiser_and_resumes(dataset, tmp_path, monkeypatch):
    import torch

    from lbf.train import loop
    from lbf.train.loop import train

    kw = dict(lr_schedule="cosine", lr_min_factor=0.1, lr=0.01, epochs=2)
    straight, split = tmp_path / "s", tmp_path / "p"
    train(_cfg(dataset, straight, **kw), log=lambda s: None)
    real = loop.train_epoch

    def interrupted(state, bank, cfg, epoch, *a, **k):
        if epoch == 2:
            raise KeyboardInterrupt
        return real(state, bank, cfg, epoch, *a, **k)

    monkeypatch.setattr(loop, "train_epoch", interrupted)
    with pytest.raises(KeyboardInterrupt):  # killed during epoch 2: the folder keeps epoch 1
        train(_cfg(dataset, split, **kw), log=lambda s: None)
    monkeypatch.setattr(loop, "train_epoch", real)
    train(_cfg(dataset, split, **kw), log=lambda s: None)
    a, b = _state(straight), _state(split)
    assert a["training_state"]["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.001)
    for k in a["state_dict"]:
        torch.testing.assert_close(a["state_dict"][k], b["state_dict"][k], rtol=0, atol=1e-6)


def test_image_weights_equalise_relative_errors(monkeypatch, tmp_path):
    """baseline weights are G / b_i (G the geometric mean of the baselines), cached by scene and spp."""
    import math
    from types import SimpleNamespace

    from lbf.train import weighting

    errs = {("a", 4): 0.04, ("a", 8): 0.01, ("b", 4): 0.0025}
    calls = []

    def fake(im, radius, eps):
        calls.append((im.scene_id, im.spp))
        return errs[(im.scene_id, im.spp)]

    monkeypatch.setattr(weighting, "baseline_error", fake)
    ims = [SimpleNamespace(scene_id=s, spp=n) for s, n in errs]
    w = weighting.image_weights(ims, "baseline", 3, 0.01, tmp_path)
    g = math.exp(sum(math.log(v) for v in errs.values()) / 3)  # 0.01
    assert w == pytest.approx([g / 0.04, g / 0.01, g / 0.0025])
    assert w[0] * 0.04 == pytest.approx(w[2] * 0.0025)  # weighted errors are equal
    assert len(calls) == 3
    assert weighting.image_weights(ims, "baseline", 3, 0.01, tmp_path) == pytest.approx(w) and len(calls) == 3
    assert weighting.image_weights(ims, "none", 3, 0.01, tmp_path) == [1.0, 1.0, 1.0]


def test_baseline_error_is_the_fixed_filter_relmse(dataset):
    """baseline_error equals the relMSE of the typical-θ filter on the stride-3 grid, computed directly."""
    import torch

    from lbf.dataset import load_manifest
    from lbf.filter.config import FilterConfig
    from lbf.filter.torch_filter import filter_image
    from lbf.train.data import load_images
    from lbf.train.weighting import _fixed_theta, baseline_error

    m = load_manifest(dataset)
    im = load_images(m, [m.scenes[0].id], (4,), dataset / ".lbf_cache", False)[0][0]
    h, w = im.inputs.height, im.inputs.width
    out = filter_image(im.inputs, np.tile(_fixed_theta(6), (h, w, 1)), FilterConfig(radius=3), dtype=torch.float32)
    sub, ref = out[1::3, 1::3], im.reference[1::3, 1::3]
    want = float(np.mean((sub.astype(np.float64) - ref) ** 2 / (ref.astype(np.float64) ** 2 + 0.01)))
    assert baseline_error(im, 3, 0.01) == pytest.approx(want, rel=1e-4)


def test_image_weighting_changes_training_and_geo_selection(dataset, tmp_path):
    import csv as _csv

    from lbf.train.loop import train

    plain, weighted = tmp_path / "plain", tmp_path / "w"
    train(_cfg(dataset, plain, epochs=1, image_weight="none"), log=lambda s: None)
    s = train(_cfg(dataset, weighted, epochs=2, image_weight="baseline", select_by="geo"), log=lambda s: None)
    assert _state(plain)["metrics_history"][0]["train_loss"] != _state(weighted)["metrics_history"][0]["train_loss"]
    rows = list(_csv.DictReader(open(weighted / "metrics.csv")))
    geo = [float(r["val_relmse_geo"]) for r in rows]
    assert all(0 < g <= float(r["val_relmse"]) + 1e-12 for g, r in zip(geo, rows))  # geo mean <= mean
    assert s["best_val_relmse"] == pytest.approx(min(geo))


def test_exclude_families(dataset, tmp_path):
    from types import SimpleNamespace

    from lbf.errors import UsageError
    from lbf.train.loop import train, used_scene_ids

    fake = SimpleNamespace(scenes=[SimpleNamespace(id="0000_dof", family="dof"),
                                   SimpleNamespace(id="0001_motion", family="motion"),
                                   SimpleNamespace(id="0002_glass", family="glass")])
    cfg = _cfg(dataset, tmp_path / "x", exclude_families=("motion", "nothing"))
    assert used_scene_ids(cfg, fake) == ["0000_dof", "0002_glass"]
    # by default no family is excluded, but a scene whose shutter had fewer instants than its reference has
    # samples (motion rendered before the datagen fix: time_strata 4) is left out and named
    old, new = ({"time_strata": 4}, 4096), ({"time_strata": 1 << 16}, 4096)
    fake = SimpleNamespace(scenes=[SimpleNamespace(id="0000_dof", family="dof", params={"time_strata": 1}, ref_spp=1024),
                                   SimpleNamespace(id="0001_motion", family="motion", params=old[0], ref_spp=old[1]),
                                   SimpleNamespace(id="0002_motion", family="motion", params=new[0], ref_spp=new[1])])
    said = []
    assert used_scene_ids(_cfg(dataset, tmp_path / "z"), fake, said.append) == ["0000_dof", "0002_motion"]
    assert len(said) == 1 and "0001_motion" in said[0] and "0002_motion" not in said[0]
    # the synthetic dataset's scenes are all of family 'synthetic': excluding it leaves none to train on
    with pytest.raises(UsageError, match="0 scene"):
        train(_cfg(dataset, tmp_path / "y", exclude_families=("synthetic",), val_scenes=0), log=lambda s: None)
    assert not (tmp_path / "y" / "config.json").exists()


def _extra_dataset(root, seed=0):
    """A dataset of the fixture's scene ids with only the 8-spp level (its config says so)."""
    from lbf.dataset import load_manifest, save_manifest

    write_synthetic_dataset(root, scenes=3, size=20, spp_levels=(8,), seed=seed)
    m = load_manifest(root)
    m.config = {"spp": [8]}
    save_manifest(m)
    return root


def test_extra_data_adds_the_same_scenes_on_the_same_side(dataset, tmp_path):
    from pathlib import Path

    from lbf.dataset import load_manifest
    from lbf.train.loop import RunPaths, load_data, train

    extra = _extra_dataset(tmp_path / "extra")
    cfg = _cfg(dataset, tmp_path / "run", extra_data=(str(extra),), epochs=1)
    (tmp_path / "run").mkdir()
    data = load_data(cfg, load_manifest(dataset), RunPaths(tmp_path / "run"), lambda s: None)
    assert data.problems == []
    tag = str(Path(extra).resolve())
    train_keys = sorted((im.scene_id, im.spp, im.source) for im in data.train_images)
    val_keys = sorted((im.scene_id, im.spp, im.source) for im in data.val_images)
    assert train_keys == sorted([(s, n, "") for s in data.train_ids for n in (4, 8)] +
                                [(s, 8, tag) for s in data.train_ids])
    assert val_keys == sorted([(s, n, "") for s in data.val_ids for n in (4, 8)] + [(s, 8, tag) for s in data.val_ids])
    logs = []
    train(cfg, log=logs.append)
    assert any("training on 6 images" in s and "validating on 3" in s for s in logs)


def test_extra_data_of_other_scenes_is_refused(dataset, tmp_path, capsys):
    extra = _extra_dataset(tmp_path / "other", seed=5)  # same ids, other seeds
    rc, err = _lbf(_argv(dataset, tmp_path / "run", **{"--extra-data": extra}), capsys)
    assert rc == 2 and "not the same scenes" in err and err.count("\n") == 1


def test_image_weights_keep_sources_apart(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from lbf.train import weighting

    errs = {"": 0.04, "/x": 0.01}
    monkeypatch.setattr(weighting, "baseline_error", lambda im, r, e: errs[im.source])
    ims = [SimpleNamespace(scene_id="a", spp=4, source=s) for s in errs]
    assert weighting.image_weights(ims, "baseline", 3, 0.01, tmp_path) == pytest.approx([0.5, 2.0])
    assert weighting.image_weights(ims, "baseline", 3, 0.01, tmp_path) == pytest.approx([0.5, 2.0])  # cached apart


def _run_folder_without(dataset, run, field: str):
    """A run folder whose config.json lacks ``field``, as written before that option existed."""
    from lbf.config import config_to_dict

    run.mkdir()
    saved = config_to_dict(_cfg(dataset, run))
    del saved[field]
    (run / "config.json").write_text(json.dumps(saved))
    return run


def test_color_distance_auto_resolves_by_variant_and_old_runs_resume_linear(dataset, tmp_path):
    """auto = compressed for the bilateral variants, linear for nlm; compressed + nlm is a usage error; a run
    folder saved before the option existed (no color_distance in config.json) counts as linear, so auto is
    refused there and --color-distance linear accepted."""
    from dataclasses import replace

    from lbf.errors import UsageError
    from lbf.train.loop import check_run_folder, filter_config_of

    assert filter_config_of(_cfg(dataset, tmp_path / "a")).color_distance == "compressed_prefiltered"  # the guide
    assert filter_config_of(_cfg(dataset, tmp_path / "a", color_guide=False)).color_distance == "compressed"
    assert filter_config_of(_cfg(dataset, tmp_path / "b", variant="nlm")).color_distance == "linear"
    with pytest.raises(UsageError, match="nlm"):
        _cfg(dataset, tmp_path / "c", variant="nlm", color_distance="compressed").validate()
    with pytest.raises(UsageError, match="nlm"):
        _cfg(dataset, tmp_path / "c", variant="nlm", color_distance="compressed_local").validate()
    assert filter_config_of(_cfg(dataset, tmp_path / "d", color_distance="compressed_local")).color_distance \
        == "compressed_local"
    old = _run_folder_without(dataset, tmp_path / "old", "color_distance")
    with pytest.raises(Exception, match="color_distance: saved 'linear', given 'auto'"):
        check_run_folder(_cfg(dataset, old))
    check_run_folder(replace(_cfg(dataset, old), color_distance="linear"))


def test_color_guide_applies_to_the_compressed_distance_and_old_runs_resume_without_it(dataset, tmp_path):
    """--color-guide (the default) turns the compressed distance into the prefiltered guide's and leaves the
    others alone; a run folder from before the option (no color_guide in config.json) resumes only with
    --no-color-guide."""
    from dataclasses import replace

    from lbf.train.loop import check_run_folder, filter_config_of

    for given, want in (("compressed", "compressed_prefiltered"), ("linear", "linear"),
                        ("compressed_local", "compressed_local"), ("compressed_prefiltered", "compressed_prefiltered")):
        assert filter_config_of(_cfg(dataset, tmp_path / "a", color_distance=given)).color_distance == want
    assert filter_config_of(_cfg(dataset, tmp_path / "a", variant="nlm")).color_distance == "linear"
    old = _run_folder_without(dataset, tmp_path / "old", "color_guide")
    with pytest.raises(Exception, match="color_guide: saved False, given True"):
        check_run_folder(_cfg(dataset, old))
    check_run_folder(replace(_cfg(dataset, old), color_guide=False))


def test_run_from_before_albedo_demodulation_resumes_only_without_it(dataset, tmp_path):
    """A config.json without albedo_demodulation was trained without it: the default (on) is refused there,
    --no-albedo-demodulation accepted; a new run records the field."""
    from dataclasses import replace

    from lbf.train.loop import check_run_folder

    assert _cfg(dataset, tmp_path).albedo_demodulation is True
    old = _run_folder_without(dataset, tmp_path / "old", "albedo_demodulation")
    with pytest.raises(Exception, match="albedo_demodulation: saved False, given True"):
        check_run_folder(_cfg(dataset, old))
    check_run_folder(replace(_cfg(dataset, old), albedo_demodulation=False))


def test_run_from_before_the_colour_weight_floor_and_guard_resumes_only_without_them(dataset, tmp_path):
    """A config.json without color_weight_floor / color_guard_radius was trained without them: the recipe's
    values are refused there, 0 accepted."""
    from dataclasses import replace

    from lbf.train.loop import check_run_folder

    for field, off in (("color_weight_floor", 0.0), ("color_guard_radius", 0)):
        old = _run_folder_without(dataset, tmp_path / field, field)
        with pytest.raises(Exception, match=f"{field}: saved"):
            check_run_folder(_cfg(dataset, old))
        check_run_folder(replace(_cfg(dataset, old), **{field: off}))
