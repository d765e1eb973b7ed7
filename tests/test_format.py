"""The buffer format: round trips and validation errors (docs/format.md)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lbf import channels as ch
from lbf import exr
from lbf.buffers import BufferError, PixelBuffers, Reference
from lbf.stats import stats_from_samples
from lbf.synthetic import synthetic_buffers


def test_buffers_round_trip(tmp_path):
    bufs, ref = synthetic_buffers(16, 24, 4, seed=3, with_samples=True)
    p = tmp_path / "scene_spp4.exr"
    exr.write_buffers(p, bufs)
    back = exr.read_buffers(p, load_samples=True)
    assert back.spp == 4 and back.height == 16 and back.width == 24
    assert back.attributes["scene_id"] == "synthetic-3" and back.attributes["seed"] == 3
    for f in ch.PRIMARY_FEATURES:
        for s in ch.STATS:
            np.testing.assert_array_equal(back[f].stat(s), bufs[f].stat(s))
    np.testing.assert_array_equal(back.samples.data, bufs.samples.data)
    rp = tmp_path / "ref.exr"
    exr.write_reference(rp, ref)
    rback = exr.read_reference(rp)
    np.testing.assert_array_equal(rback.mean, ref.mean)
    assert rback.spp == ref.spp


def test_stats_match_hand_computation():
    x = np.array([1.0, 3.0, 2.0, 6.0], np.float32).reshape(1, 1, 4, 1)
    st = stats_from_samples(x)
    assert st["mean"][0, 0, 0] == pytest.approx(3.0)
    # sample variance (n-1) = (4+0+1+9)/3 = 14/3, variance of the mean = 14/12
    assert st["var"][0, 0, 0] == pytest.approx(14 / 12)
    assert st["half0"][0, 0, 0] == pytest.approx(2.0)
    assert st["half1"][0, 0, 0] == pytest.approx(4.0)


def _rewrite_without(src, dst, drop=None, poison=None):
    import OpenEXR

    f = OpenEXR.File(str(src), separate_channels=True)
    header = dict(f.header())
    planes = {k: np.array(v.pixels) for k, v in f.channels().items() if k != drop}
    if poison:
        planes[poison][0, 0] = np.nan
        planes[poison][1, 1] = np.inf
    keep = {k: v for k, v in header.items() if k not in ("channels", "dataWindow", "displayWindow")}
    OpenEXR.File(keep, planes).write(str(dst))


@pytest.fixture
def written(tmp_path):
    bufs, _ = synthetic_buffers(8, 8, 4, seed=0)
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    return p


def test_missing_channel_is_named(written, tmp_path):
    bad = tmp_path / "bad.exr"
    _rewrite_without(written, bad, drop="normal.var.Y")
    with pytest.raises(BufferError, match=r"bad\.exr.*missing channels normal\.var\.Y"):
        exr.read_buffers(bad)


def test_nan_inf_are_counted(written, tmp_path):
    bad = tmp_path / "nan.exr"
    _rewrite_without(written, bad, poison="color.mean.G")
    with pytest.raises(BufferError, match=r"nan\.exr.*color\.mean\.G holds 2 NaN/Inf"):
        exr.read_buffers(bad)


def test_truncated_and_foreign_files(written, tmp_path):
    data = written.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(BufferError, match=r"cut\.exr: unreadable or truncated"):
        exr.read_buffers(cut)
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(BufferError, match=r"junk\.exr: not an OpenEXR file"):
        exr.read_buffers(junk)
    with pytest.raises(BufferError, match=r"missing\.exr: no such file"):
        exr.read_buffers(tmp_path / "missing.exr")


def test_reference_is_not_buffers(tmp_path):
    _, ref = synthetic_buffers(8, 8, 4)
    p = tmp_path / "ref.exr"
    exr.write_reference(p, ref)
    with pytest.raises(BufferError, match="is an lbf 'reference' file"):
        exr.read_buffers(p)


@pytest.mark.parametrize("spp", [3, 1, 0])
def test_odd_or_small_spp_refused(tiny_buffers, spp):
    bufs, _ = tiny_buffers
    with pytest.raises(BufferError, match="even spp >= 2"):
        dataclasses.replace(bufs, spp=spp)


def test_wrong_shape_and_dtype_refused(tiny_buffers):
    bufs, _ = tiny_buffers
    feats = dict(bufs.features)
    feats[ch.WORLD] = dataclasses.replace(feats[ch.WORLD], mean=feats[ch.WORLD].mean[:, :, :2].copy())
    with pytest.raises(BufferError, match=r"world\.mean has shape"):
        PixelBuffers(feats, bufs.spp)
    feats = dict(bufs.features)
    feats[ch.COLOR] = dataclasses.replace(feats[ch.COLOR], var=feats[ch.COLOR].var.astype(np.float64))
    with pytest.raises(BufferError, match=r"color\.var has dtype float64"):
        PixelBuffers(feats, bufs.spp)


def test_samples_sidecar_validation(tmp_path):
    bufs, _ = synthetic_buffers(8, 8, 4, with_samples=True)
    p = tmp_path / "s.exr"
    exr.write_buffers(p, bufs)
    side = exr.samples_path(p)
    assert side.name == "s.samples.npz"
    side.write_bytes(side.read_bytes()[:100])
    with pytest.raises(BufferError, match=r"s\.samples\.npz: unreadable"):
        exr.read_buffers(p, load_samples=True)
    exr.read_buffers(p)  # without samples the buffers still load


def test_rgb_round_trip_and_atomic_write(tmp_path, rng):
    img = rng.random((5, 7, 3), dtype=np.float32)
    p = tmp_path / "out.exr"
    exr.write_rgb(p, img)
    np.testing.assert_array_equal(exr.read_rgb(p), img)
    assert [q.name for q in tmp_path.iterdir()] == ["out.exr"]  # no temporary left behind


def test_config_flags_accept_optional_fields():
    import argparse
    from dataclasses import dataclass, field

    from lbf.config import add_config_arguments, config_from_args

    @dataclass(frozen=True)
    class Demo:
        name: str | None = field(default=None, metadata={"help": "a name"})
        sizes: tuple[int, ...] = (1, 2)
        fast: bool = False

    p = argparse.ArgumentParser()
    add_config_arguments(p, Demo)
    cfg = config_from_args(Demo, p.parse_args(["--name", "x", "--sizes", "3", "4", "--fast"]))
    assert cfg == Demo(name="x", sizes=(3, 4), fast=True)
    assert config_from_args(Demo, p.parse_args([])) == Demo()


def test_atomic_write_gives_normal_file_mode(tmp_path):
    import os
    import stat

    from lbf.fsutil import write_text_atomic

    p = tmp_path / "a.txt"
    write_text_atomic(p, "hi")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask
