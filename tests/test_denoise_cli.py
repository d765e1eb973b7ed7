"""`lbf denoise`, tiling and the inference methods (lbf/inference/)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lbf import channels as ch
from lbf import exr
from lbf.config import config_to_dict
from lbf.inference import cli, method, tiling
from lbf.synthetic import synthetic_buffers

REPO = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------ helpers

def export_model(path: Path, seed: int = 0, **filter_options) -> Path:
    """Export a seeded, freshly initialised LBFNet (torch in this process only) to ``path``."""
    torch = pytest.importorskip("torch")
    from lbf.export.onnx_export import export_checkpoint
    from lbf.filter.config import FilterConfig
    from lbf.model import LBFNet

    torch.manual_seed(seed)
    config = FilterConfig(**filter_options)
    net = LBFNet(n_outputs=config.num_theta, feature_mean=np.full(36, 0.1), feature_std=np.full(36, 0.5))
    ckpt = {**net.to_checkpoint(), "filter_config": config_to_dict(config),
            "feature_names": list(ch.SECONDARY_FEATURE_NAMES), "train_config": {"seed": seed}}
    export_checkpoint(ckpt, path)
    return path


def write_input(path: Path, h: int = 24, w: int = 20, spp: int = 4, seed: int = 0, samples: bool = False) -> Path:
    bufs, _ = synthetic_buffers(h, w, spp, seed=seed, with_samples=samples)
    exr.write_buffers(path, bufs)
    return path


def rewrite_planes(src: Path, dst: Path, drop: tuple[str, ...] = (), poison: dict | None = None) -> None:
    """Copy an EXR dropping channels or writing values at pixels: poison = {channel: [(y, x, value)]}."""
    import OpenEXR

    f = OpenEXR.File(str(src), separate_channels=True)
    header = {k: v for k, v in f.header().items() if k not in ("channels", "dataWindow", "displayWindow")}
    planes = {k: np.array(v.pixels) for k, v in f.channels().items() if k not in drop}
    for name, cells in (poison or {}).items():
        for y, x, v in cells:
            planes[name][y, x] = v
    OpenEXR.File(header, planes).write(str(dst))


def run_cli(*args: str) -> int:
    """`lbf denoise ARGS` as the command line runs it (errors become one line and exit 2 in lbf.cli)."""
    from lbf.cli import main as lbf_main

    return lbf_main(["denoise", *[str(a) for a in args]])


# ------------------------------------------------------------------ tiling framework

def test_tile_grid_partitions_the_image():
    grid = tiling.tile_grid(70, 45, tile=20, halo=5, align=8)  # tile -> 24, halo -> 8
    cover = np.zeros((70, 45), int)
    for t in grid:
        cover[t.y0:t.y1, t.x0:t.x1] += 1
        assert t.py0 <= t.y0 < t.y1 <= t.py1 and t.px0 <= t.x0 < t.x1 <= t.px1
        assert t.py0 % 8 == 0 and t.px0 % 8 == 0
        assert t.py0 == max(0, t.y0 - 8) and t.py1 == min(70, t.y1 + 8)
    assert (cover == 1).all()
    assert len(grid) == 3 * 2
    assert len(tiling.tile_grid(70, 45, tile=0, halo=5)) == 1


def _box_mean(buffers, r: int) -> np.ndarray:
    """Clamped-window (2r+1)^2 mean of the colour, summed in a fixed order: a local op with radius r."""
    c = buffers.color.astype(np.float64)
    h, w = c.shape[:2]
    acc = np.zeros_like(c)
    cnt = np.zeros((h, w, 1))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ys, xs = slice(max(0, -dy), min(h, h - dy)), slice(max(0, -dx), min(w, w - dx))
            yd, xd = slice(max(0, dy), min(h, h + dy)), slice(max(0, dx), min(w, w + dx))
            acc[ys, xs] += c[yd, xd]
            cnt[ys, xs] += 1
    return (acc / cnt).astype(np.float32)


def test_run_tiled_equals_untiled_with_enough_halo():
    bufs, _ = synthetic_buffers(37, 29, 4, seed=2)
    full = _box_mean(bufs, 3)
    tiled = tiling.run_tiled(bufs, lambda b: _box_mean(b, 3), tile=8, halo=3)
    np.testing.assert_array_equal(tiled, full)
    short = tiling.run_tiled(bufs, lambda b: _box_mean(b, 3), tile=8, halo=2)
    assert np.abs(short - full).max() > 1e-4  # a too-small halo shows at the seams: the test can fail


# ------------------------------------------------------------------ the filter methods

def test_cbf_params_and_validation():
    p = method.CBFParams()
    np.testing.assert_allclose(p.theta, [0.02, 0.0, 0.02, 0.18, 1.6, 2.6])
    from lbf.filter.config import TYPICAL_THETA

    assert list(TYPICAL_THETA)[:len(ch.THETA_NAMES)] == list(ch.THETA_NAMES)
    with pytest.raises(ValueError, match="texture1"):
        method.CBFParams(texture1=-1.0)
    with pytest.raises(TypeError):
        method.FixedThetaDenoiser(sigma=3)


def test_default_model_missing_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(method, "DEFAULT_MODEL", tmp_path / "default.onnx")
    with pytest.raises(method.ModelError, match="no default model installed"):
        method.LBFDenoiser()


@pytest.mark.slow  # ~10 s warm; minutes when numba has to compile the features on a loaded machine
@pytest.mark.parametrize("demodulate", [False, True])
def test_lbf_tiled_equals_untiled(tmp_path, demodulate):
    pytest.importorskip("lbf.features")
    model = export_model(tmp_path / "m.onnx", radius=4, albedo_demodulation=demodulate)
    from lbf.features import PREPROCESS_HALO

    den = method.LBFDenoiser(model=model, tile=16)  # rounded up to TILE_ALIGN (64), as is the halo
    assert den.halo == PREPROCESS_HALO + 4 + 1
    bufs, _ = synthetic_buffers(40, 160, 4, seed=3)
    grid = tiling.tile_grid(bufs.height, bufs.width, 16, den.halo, method.TILE_ALIGN)
    # three tiles across, two of them real crops (the last starts at x=64): seams are exercised
    assert [(t.px0, t.px1) for t in grid] == [(0, 128), (0, 160), (64, 160)]
    tiled = den.denoise(bufs)
    full = den.denoise_untiled(bufs)
    assert tiled.shape == (bufs.height, bufs.width, 3) and np.isfinite(tiled).all()
    np.testing.assert_array_equal(tiled, full)
    assert np.abs(full - bufs.color).mean() > 1e-3  # it filtered something


def test_cbf_reduces_error_on_synthetic_scene():
    pytest.importorskip("lbf.features")
    from lbf.metrics import relmse

    bufs, ref = synthetic_buffers(40, 40, 4, seed=4)
    out = method.FixedThetaDenoiser(radius=5, tile=0).denoise(bufs)
    assert relmse(out, ref.mean) < 0.5 * relmse(bufs.color, ref.mean)


# ------------------------------------------------------------------ the command

def test_noisy_method_round_trip(tmp_path, capsys):
    inp = write_input(tmp_path / "in.exr")
    out = tmp_path / "out.exr"
    assert run_cli(inp, "-o", out, "--method", "noisy") == 0
    np.testing.assert_array_equal(exr.read_rgb(out), exr.read_buffers(inp).color)
    assert exr.read_header(out)["lbf_method"] == "noisy"
    assert "-> " in capsys.readouterr().err


@pytest.mark.parametrize("case", ["missing", "not_exr", "same", "exists", "suffix", "reference"])
def test_bad_paths(tmp_path, capsys, case):
    inp = write_input(tmp_path / "in.exr")
    out = tmp_path / "out.exr"
    before = inp.read_bytes()
    if case == "missing":
        args, msg = (tmp_path / "none.exr", "-o", out), "no such file"
    elif case == "not_exr":
        (tmp_path / "fake.exr").write_text("hello")
        args, msg = (tmp_path / "fake.exr", "-o", out), "not an OpenEXR file"
    elif case == "same":
        args, msg = (inp, "-o", tmp_path / "." / "in.exr", "--force"), "is the input"
    elif case == "exists":
        out.write_bytes(b"keep me")
        args, msg = (inp, "-o", out), "--force"
    elif case == "suffix":
        args, msg = (inp, "-o", tmp_path / "out.png"), "must end in .exr"
    else:
        bufs, ref = synthetic_buffers(8, 8, 4)
        exr.write_reference(tmp_path / "ref.exr", ref)
        args, msg = (tmp_path / "ref.exr", "-o", out), "expected 'buffers'"
    assert run_cli(*args, "--method", "noisy") == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert inp.read_bytes() == before
    if case == "exists":
        assert out.read_bytes() == b"keep me"
    elif case != "same":
        assert not out.exists()


def test_missing_channels_are_all_named(tmp_path, capsys):
    inp = write_input(tmp_path / "in.exr")
    rewrite_planes(inp, tmp_path / "cut.exr", drop=("normal.var.Y", "visibility.half1.V"))
    assert run_cli(tmp_path / "cut.exr", "-o", tmp_path / "o.exr", "--method", "noisy") == 2
    err = capsys.readouterr().err
    assert "missing channels normal.var.Y, visibility.half1.V" in err


def test_nan_inf_refused_then_sanitized(tmp_path, capsys):
    inp = write_input(tmp_path / "in.exr", h=12, w=10)
    bad = tmp_path / "bad.exr"
    rewrite_planes(inp, bad, poison={"color.mean.G": [(1, 1, np.nan), (2, 3, np.inf)],
                                     "color.mean.B": [(0, 0, -np.inf)], "world.mean.X": [(0, 0, -np.inf)]})
    out = tmp_path / "o.exr"
    assert run_cli(bad, "-o", out, "--method", "noisy") == 2
    err = capsys.readouterr().err
    # noisy reads only the colour mean: the NaN/Inf of world.mean.X do not concern it
    assert "3 NaN/Inf values in 2 channel(s)" in err and "color.mean.G (2)" in err and "--sanitize" in err
    assert not out.exists()
    assert run_cli(bad, "-o", out, "--method", "noisy", "--sanitize") == 0
    assert "sanitized 3 NaN/Inf values" in capsys.readouterr().err
    img = exr.read_rgb(out)
    clean = exr.read_buffers(inp).color
    assert img[1, 1, 1] == 0.0  # NaN -> 0
    g = clean[..., 1].copy()
    g[1, 1], g[2, 3] = 0.0, -1.0
    assert img[2, 3, 1] == g.max()  # +Inf -> the channel's largest finite value
    assert img[0, 0, 2] == clean[..., 2].ravel()[1:].min()  # -Inf -> the smallest finite value
    mask = np.ones(img.shape[:2], bool)
    mask[1, 1] = mask[2, 3] = mask[0, 0] = False
    np.testing.assert_array_equal(img[mask], clean[mask])
    bufs, counts = exr.read_buffers_sanitized(bad)
    assert counts == {"color.mean.G": 2, "color.mean.B": 1, "world.mean.X": 1}
    assert bufs[ch.WORLD].mean[0, 0, 0] == exr.read_buffers(inp)[ch.WORLD].mean[..., 0].ravel()[1:].min()


def test_option_errors(tmp_path, capsys):
    inp = write_input(tmp_path / "in.exr")
    assert run_cli(inp, "-o", tmp_path / "o.exr", "--method", "noisy", "--model", "m.onnx") == 2
    assert "--model applies to --method lbf and lbf-select only" in capsys.readouterr().err
    assert run_cli(inp, "-o", tmp_path / "o.exr", "--method", "cbf", "--tile", "-3") == 2
    assert "--tile -3" in capsys.readouterr().err


def test_auto_tile_is_untiled_up_to_one_megapixel():
    assert cli.AUTO_UNTILED_MAX_PIXELS == 1 << 20 and cli.AUTO_TILE == 768
    assert cli.auto_tile(720, 1280) == 0          # 921 600 px
    assert cli.auto_tile(1024, 1024) == 0         # exactly 1 << 20
    assert cli.auto_tile(1024, 1025) == 768
    assert cli.auto_tile(1080, 1920) == 768
    assert cli._tile_arg("auto") is None and cli._tile_arg("64") == 64


def test_tile_auto_gives_the_tiled_result(tmp_path, monkeypatch, capsys):
    """--tile auto (the default) picks tiles above the limit and none below; every choice gives the same image."""
    inp = write_input(tmp_path / "in.exr", h=40, w=160, seed=5)
    picked = []
    real_auto = cli.auto_tile

    def spy(h, w):
        picked.append(real_auto(h, w))
        return picked[-1]

    monkeypatch.setattr(cli, "auto_tile", spy)
    outs = {}
    for name, extra in (("default", ()), ("auto", ("--tile", "auto")), ("zero", ("--tile", "0"))):
        assert run_cli(inp, "-o", tmp_path / f"{name}.exr", "--method", "cbf", "-q", *extra) == 0
        outs[name] = exr.read_rgb(tmp_path / f"{name}.exr")
    monkeypatch.setattr(cli, "AUTO_UNTILED_MAX_PIXELS", 40 * 160 - 1)  # now the image is "large": AUTO_TILE-px tiles
    monkeypatch.setattr(cli, "AUTO_TILE", 64)
    assert run_cli(inp, "-o", tmp_path / "small.exr", "--method", "cbf", "-q") == 0
    outs["tiled"] = exr.read_rgb(tmp_path / "small.exr")
    assert picked == [0, 0, 64]  # --tile 0 asks for nothing
    for name in ("default", "auto", "tiled"):
        np.testing.assert_array_equal(outs[name], outs["zero"])
    with pytest.raises(SystemExit) as exc:  # argparse's own usage error
        run_cli(inp, "-o", tmp_path / "x.exr", "--tile", "big")
    assert exc.value.code == 2 and "'auto'" in capsys.readouterr().err


def test_mismatched_model_is_refused(tmp_path, capsys):
    onnx = pytest.importorskip("onnx")
    good = export_model(tmp_path / "good.onnx")
    proto = onnx.load(str(good))
    for p in proto.metadata_props:
        if p.key == "lbf.theta_names":
            p.value = '["spatial", "world"]'
    onnx.save(proto, str(tmp_path / "bad.onnx"))
    inp = write_input(tmp_path / "in.exr")
    assert run_cli(inp, "-o", tmp_path / "o.exr", "--model", tmp_path / "bad.onnx") == 2
    err = capsys.readouterr().err
    assert "predicts 2 filter parameters" in err and not (tmp_path / "o.exr").exists()
    (tmp_path / "junk.onnx").write_text("junk")
    assert run_cli(inp, "-o", tmp_path / "o.exr", "--model", tmp_path / "junk.onnx") == 2
    assert "not a readable ONNX model" in capsys.readouterr().err


_NO_TORCH_SCRIPT = """
import sys
from lbf.cli import main
rc = main(sys.argv[1:])
loaded = sorted(m for m in ("torch", "mitsuba", "drjit") if m in sys.modules)
print("LOADED=" + ",".join(loaded))
sys.exit(rc)
"""


@pytest.mark.parametrize("which", [pytest.param("lbf", marks=pytest.mark.slow), "noisy"])
def test_denoise_never_imports_torch(tmp_path, which):
    pytest.importorskip("lbf.features")
    inp = write_input(tmp_path / "in.exr", h=40, w=36)
    args = ["denoise", str(inp), "-o", str(tmp_path / "o.exr"), "--method", which, "-q"]
    if which == "lbf":
        args += ["--model", str(export_model(tmp_path / "m.onnx", radius=3)), "--tile", "16"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    res = subprocess.run([sys.executable, "-c", _NO_TORCH_SCRIPT, *args], capture_output=True, text=True,
                         env=env, cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "LOADED=\n" in res.stdout  # neither torch nor mitsuba
    img = exr.read_rgb(tmp_path / "o.exr")
    assert img.shape == (40, 36, 3) and np.isfinite(img).all()


_END_PROCESS_SCRIPT = """
import atexit, sys
from lbf.cli import end_process
atexit.register(lambda: print("atexit ran", file=sys.stderr))
print("buffered", end="")
end_process(int(sys.argv[1]))
print("not reached")
"""


def test_end_process_runs_atexit_flushes_and_keeps_the_status(tmp_path):
    """The own process of `lbf denoise` ends through end_process: its atexit handlers run, buffered output is
    written, the status is the command's, and nothing after it runs."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for code in (0, 2):
        res = subprocess.run([sys.executable, "-c", _END_PROCESS_SCRIPT, str(code)], capture_output=True, text=True,
                             env=env, cwd=tmp_path, timeout=60)
        assert (res.returncode, res.stdout, res.stderr) == (code, "buffered", "atexit ran\n")


def test_denoise_command_ends_with_its_status_and_output(tmp_path):
    """`python -m lbf denoise` (its own process, so it ends through end_process): status 0, the summary line on
    stderr, the output in place; a second run without --force: status 2 and the one-line error."""
    inp = write_input(tmp_path / "in.exr", h=24, w=20)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "lbf", "denoise", str(inp), "-o", str(tmp_path / "o.exr"), "--method", "noisy"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "-> " in res.stderr and "with noisy" in res.stderr
    assert exr.read_rgb(tmp_path / "o.exr").shape == (24, 20, 3)
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert res.returncode == 2 and "exists; pass --force" in res.stderr
