"""EXR reading for speed: channel subsets, the plain (uncompressed) reader, compressed files of earlier lbf versions."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lbf import channels as ch
from lbf import exr
from lbf.buffers import ALL_STAT_KEYS, BufferError
from lbf.methods import create_method, method_class, method_reads
from lbf.synthetic import synthetic_buffers

REPO = Path(__file__).resolve().parent.parent
COLOR_MEAN = ch.stat_key(ch.COLOR, ch.MEAN)


def _planes(path: Path) -> tuple[dict, dict]:
    import OpenEXR

    f = OpenEXR.File(str(path), separate_channels=True)
    header = {k: v for k, v in f.header().items() if k not in ("channels", "dataWindow", "displayWindow")}
    return header, {k: np.array(v.pixels) for k, v in f.channels().items()}


def _write_with_library(path: Path, header: dict, planes: dict, compression: str) -> None:
    """A file as libOpenEXR writes it with ``compression`` (lbf before this change wrote ZIP)."""
    import OpenEXR

    OpenEXR.File(dict(header, compression=getattr(OpenEXR, compression)), dict(planes)).write(str(path))


def _assert_same(a, b, keys=ALL_STAT_KEYS) -> None:
    for key in keys:
        feat, stat = key.split(".")
        got, want = a[feat].stat(stat), b[feat].stat(stat)
        assert got.dtype == np.float32 and got.flags.c_contiguous
        np.testing.assert_array_equal(got, want, err_msg=key)


@pytest.fixture
def bufs():
    return synthetic_buffers(13, 21, 4, seed=5)[0]


def test_default_is_uncompressed_and_earlier_zip_files_read_the_same(tmp_path, bufs):
    plain = tmp_path / "plain.exr"
    exr.write_buffers(plain, bufs)
    header, planes = _planes(plain)
    import OpenEXR

    assert header["compression"] == OpenEXR.NO_COMPRESSION
    assert exr._plain_layout(plain) is not None  # the fast path applies to what lbf writes now
    for comp in ("ZIP_COMPRESSION", "PIZ_COMPRESSION", "ZIPS_COMPRESSION"):
        old = tmp_path / f"{comp}.exr"
        _write_with_library(old, header, planes, comp)
        assert exr._plain_layout(old) is None  # compressed: read by libOpenEXR
        _assert_same(exr.read_buffers(old), bufs)
        part = exr.read_buffers(old, stats=[ch.stat_key(ch.NORMAL, ch.VAR)])
        _assert_same(part, bufs, [COLOR_MEAN, ch.stat_key(ch.NORMAL, ch.VAR)])
    back = exr.read_buffers(plain)
    _assert_same(back, bufs)
    assert back.loaded is None and back.attributes["scene_id"] == bufs.attributes["scene_id"]
    # a writer option keeps ZIP available; it reads back identically
    zipped = tmp_path / "zip.exr"
    exr.write_buffers(zipped, bufs, compression="zip")
    assert _planes(zipped)[0]["compression"] == OpenEXR.ZIP_COMPRESSION
    _assert_same(exr.read_buffers(zipped), bufs)
    with pytest.raises(ValueError, match="compression 'lzma'"):
        exr.write_buffers(tmp_path / "x.exr", bufs, compression="lzma")


def test_subset_read_equals_full_read(tmp_path, bufs):
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    full = exr.read_buffers(p)
    for name in ("noisy", "oidn", "lbf"):
        reads = method_reads(method_class(name))
        part = exr.read_buffers(p, stats=reads)
        assert part.loaded == frozenset(reads) | {COLOR_MEAN}
        _assert_same(part, full, sorted(part.loaded))
        assert part.spp == full.spp and part.attributes == full.attributes
    noisy = exr.read_buffers(p, stats=method_reads(method_class("noisy")))
    assert sorted(noisy.features) == [ch.COLOR]
    with pytest.raises(BufferError, match="feature 'world' was not read"):
        noisy[ch.WORLD]
    with pytest.raises(BufferError, match="'var' was not read"):
        noisy[ch.COLOR].stat(ch.VAR)
    # crops (tiles) stay partial and equal the full read's crops
    crop = exr.read_buffers(p, stats=method_reads(method_class("lbf"))).crop(2, 9, 3, 17)
    _assert_same(crop, full.crop(2, 9, 3, 17), sorted(crop.loaded))
    assert ch.SCREEN not in crop.features
    with pytest.raises(BufferError, match="read in part"):
        exr.write_buffers(tmp_path / "again.exr", noisy)
    with pytest.raises(ValueError, match="unknown buffer statistics color.median"):
        exr.read_buffers(p, stats=["color.median"])


def test_partial_buffers_are_validated(bufs):
    part = exr.buffers_from_arrays({COLOR_MEAN: bufs.color}, bufs.spp, loaded=frozenset({COLOR_MEAN}))
    assert part.loaded == {COLOR_MEAN} and part.height == 13
    with pytest.raises(BufferError, match="including color.mean"):
        dataclasses.replace(part, loaded=frozenset({ch.stat_key(ch.WORLD, ch.MEAN)}))
    with pytest.raises(BufferError, match=r"color\.var holds data but is not among the loaded"):
        feats = {ch.COLOR: dataclasses.replace(part[ch.COLOR], var=bufs[ch.COLOR].var)}
        dataclasses.replace(part, features=feats)
    with pytest.raises(BufferError, match=r"features world are not among the loaded"):
        dataclasses.replace(part, features={**part.features, ch.WORLD: bufs[ch.WORLD]})
    with pytest.raises(BufferError, match="missing features screen, color, world"):
        dataclasses.replace(bufs, features={})  # full buffers still need every feature


def test_missing_channel_refused_even_when_not_read(tmp_path, bufs):
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    header, planes = _planes(p)
    del planes["texture2.half1.B"], planes["screen.var.X"]
    cut = tmp_path / "cut.exr"
    _write_with_library(cut, header, planes, "NO_COMPRESSION")
    with pytest.raises(BufferError, match=r"cut\.exr: missing channels screen\.var\.X, texture2\.half1\.B"):
        exr.read_buffers(cut, stats=[COLOR_MEAN])


def test_plain_reader_handles_half_channels_and_refuses_uint(tmp_path, bufs):
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    header, planes = _planes(p)
    half = {k: (v.astype(np.float16) if k.startswith("world.") else v) for k, v in planes.items()}
    hp = tmp_path / "half.exr"
    _write_with_library(hp, header, half, "NO_COMPRESSION")
    assert exr._plain_layout(hp).channels["world.mean.X"][0] == np.float16
    back = exr.read_buffers(hp)
    want = bufs[ch.WORLD].mean.astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(back[ch.WORLD].mean, want)
    _assert_same(back, bufs, [k for k in ALL_STAT_KEYS if not k.startswith("world.")])
    uint = dict(planes, **{"normal.mean.Y": np.zeros(planes["normal.mean.Y"].shape, np.uint32)})
    up = tmp_path / "uint.exr"
    _write_with_library(up, header, uint, "NO_COMPRESSION")
    with pytest.raises(BufferError, match=r"channel normal\.mean\.Y has dtype uint32"):
        exr.read_buffers(up)


def test_plain_reader_on_two_threads_reads_the_same(tmp_path, bufs, monkeypatch):
    """Large reads are split over two threads (exr._read_threads): with the threshold at 0 and blocks of two
    scanlines, whole files and row ranges read exactly as on one thread; set_read_threads(1) reads on one."""
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    one = exr.read_buffers(p)
    band = exr.read_buffers(p, rows=(3, bufs.height - 2))
    monkeypatch.setattr(exr, "_THREADED_READ_BYTES", 0)
    monkeypatch.setattr(exr, "_BLOCK_BYTES", 2 * (8 + exr._plain_layout(p).row_bytes))
    monkeypatch.setattr(exr, "_read_threads", 2)
    _assert_same(exr.read_buffers(p), one, ALL_STAT_KEYS)
    _assert_same(exr.read_buffers(p, rows=(3, bufs.height - 2)), band, ALL_STAT_KEYS)
    exr.set_read_threads(1)
    assert exr._read_threads == 1
    _assert_same(exr.read_buffers(p), one, ALL_STAT_KEYS)
    exr.set_read_threads(8)
    assert exr._read_threads == 2
    with pytest.raises(ValueError, match="threads"):
        exr.set_read_threads(0)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("damage", ["half", "last_byte", "table", "leader", "late_leader"])
def test_damaged_plain_files_are_one_quiet_line(tmp_path, bufs, capfd, damage, threads, monkeypatch):
    if threads == 2:  # the two-thread read (exr._read_threads) of a small file
        monkeypatch.setattr(exr, "_THREADED_READ_BYTES", 0)
        monkeypatch.setattr(exr, "_read_threads", 2)
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    data = bytearray(p.read_bytes())
    layout = exr._plain_layout(p)
    if damage == "half":
        data = data[: len(data) // 2]
    elif damage == "last_byte":
        data = data[:-1]
    elif damage == "table":
        data = data[: layout.first_chunk - 8 * bufs.height + 8]  # header plus one table entry
    else:  # the y of scanline 5's chunk (or of the second-to-last one's, in the second thread's half) is wrong
        line = 5 if damage == "leader" else bufs.height - 2
        at = layout.first_chunk + line * (8 + layout.row_bytes)
        data[at:at + 4] = (999).to_bytes(4, "little")
    bad = tmp_path / "bad.exr"
    bad.write_bytes(bytes(data))
    capfd.readouterr()
    for stats in (None, [COLOR_MEAN]):
        with pytest.raises(BufferError, match=r"bad\.exr: unreadable or truncated OpenEXR file"):
            exr.read_buffers(bad, stats=stats)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_reference_and_rgb_round_trip_uncompressed(tmp_path, rng):
    bufs, ref = synthetic_buffers(9, 7, 4, seed=2)
    exr.write_reference(tmp_path / "ref.exr", ref)
    back = exr.read_reference(tmp_path / "ref.exr")
    np.testing.assert_array_equal(back.mean, ref.mean)
    np.testing.assert_array_equal(back.var, ref.var)
    np.testing.assert_array_equal(exr.read_rgb(tmp_path / "ref.exr"), ref.mean)
    img = rng.random((9, 7, 3), dtype=np.float32)
    exr.write_rgb(tmp_path / "o.exr", img, {"lbf_method": "x"})
    np.testing.assert_array_equal(exr.read_rgb(tmp_path / "o.exr"), img)
    assert exr.read_header(tmp_path / "o.exr")["lbf_method"] == "x"
    with pytest.raises(BufferError, match="missing channels color.mean.R"):
        exr.read_rgb(_write_buffers_only_world(tmp_path))


def _write_buffers_only_world(tmp_path: Path) -> Path:
    import OpenEXR

    p = tmp_path / "w.exr"
    OpenEXR.File({"compression": OpenEXR.NO_COMPRESSION}, {"world.mean.X": np.zeros((3, 4), np.float32)}).write(str(p))
    return p


@pytest.mark.parametrize("name", ["noisy", "oidn", "cbf"])
def test_methods_give_the_same_output_from_their_declared_reads(tmp_path, name):
    """What the CLI now does (read in part) equals what it did (read everything), bit for bit."""
    if name == "oidn":
        pytest.importorskip("pyoidn")
    if name == "cbf":
        pytest.importorskip("lbf.features")
    bufs, _ = synthetic_buffers(24, 20, 4, seed=1)
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    options = {"radius": 3} if name == "cbf" else {}
    den = create_method(name, **options)
    full = den.denoise(exr.read_buffers(p))
    part = den.denoise(exr.read_buffers(p, stats=method_reads(den)))
    np.testing.assert_array_equal(part, full)
    assert np.abs(full - bufs.color).max() > 0 or name == "noisy"


@pytest.mark.slow  # exports a model (torch) and runs the lbf pipeline
def test_lbf_gives_the_same_output_from_its_declared_reads(tmp_path):
    pytest.importorskip("lbf.features")
    from test_denoise_cli import export_model

    from lbf.inference.method import LBFDenoiser

    bufs, _ = synthetic_buffers(40, 36, 4, seed=1)
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    den = LBFDenoiser(model=export_model(tmp_path / "m.onnx", radius=3), tile=16)
    full = den.denoise(exr.read_buffers(p))
    part_bufs = exr.read_buffers(p, stats=method_reads(den))
    np.testing.assert_array_equal(den.denoise(part_bufs), full)
    np.testing.assert_array_equal(den.error_estimate(part_bufs), den.error_estimate(exr.read_buffers(p)))


_IMPORTS_SCRIPT = """
import sys
from lbf.cli import main
rc = main(sys.argv[1:])
print("LOADED=" + ",".join(sorted(m for m in ("numba", "torch", "onnxruntime") if m in sys.modules)))
sys.exit(rc)
"""


@pytest.mark.parametrize("name", ["noisy", "oidn"])
def test_noisy_and_oidn_cli_import_no_numba_nor_torch(tmp_path, name):
    if name == "oidn":
        pytest.importorskip("pyoidn")
    bufs, _ = synthetic_buffers(24, 20, 4, seed=0)
    inp = tmp_path / "in.exr"
    exr.write_buffers(inp, bufs)
    args = ["denoise", str(inp), "-o", str(tmp_path / "o.exr"), "--method", name, "-q"]
    res = subprocess.run([sys.executable, "-c", _IMPORTS_SCRIPT, *args], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(REPO)), cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "LOADED=\n" in res.stdout  # pyoidn's own `import torch` was kept out too
    want = create_method(name).denoise(exr.read_buffers(inp))  # in this process (torch may be loaded here)
    np.testing.assert_array_equal(exr.read_rgb(tmp_path / "o.exr"), want)


def test_rows_read_equals_crop_of_full_read(tmp_path, bufs):
    p = tmp_path / "b.exr"
    exr.write_buffers(p, bufs)
    full = exr.read_buffers(p)
    for r0, r1 in ((0, 13), (0, 1), (4, 11), (12, 13)):
        band = exr.read_buffers(p, stats=method_reads(method_class("lbf")), rows=(r0, r1))
        _assert_same(band, full.crop(r0, r1, 0, full.width), sorted(band.loaded))
    zipped = tmp_path / "z.exr"
    exr.write_buffers(zipped, bufs, compression="zip")
    assert exr.reads_in_part(p) and not exr.reads_in_part(zipped)
    _assert_same(exr.read_buffers(zipped, rows=(3, 8)), full.crop(3, 8, 0, full.width))
    with pytest.raises(ValueError, match="rows"):
        exr.read_buffers(p, rows=(5, 14))


def _adaptive(bufs, rng):
    counts = (2 * rng.integers(1, 5, size=(bufs.height, bufs.width))).astype(np.float32)
    return dataclasses.replace(bufs, spp_map=counts, spp=float(counts.mean()) if counts.mean() % 1 else int(counts.mean()))


@pytest.mark.parametrize("case", ["uniform", "adaptive", "nan"])
def test_cli_banded_read_gives_the_same_image(tmp_path, monkeypatch, capsys, rng, case):
    """A large uncompressed file is denoised one band of rows at a time: same pixels and header as whole."""
    pytest.importorskip("lbf.features")
    from lbf.cli import main as lbf_main
    from lbf.inference import cli

    bufs, _ = synthetic_buffers(150, 40, 4, seed=2)
    if case == "adaptive":
        bufs = _adaptive(bufs, rng)
    p = tmp_path / "in.exr"
    exr.write_buffers(p, bufs)
    extra = []
    if case == "nan":  # NaN/Inf need whole channels: the command falls back to the whole read
        header, planes = _planes(p)
        planes["color.var.R"][100, 3] = np.nan
        _write_with_library(p, header, planes, "NO_COMPRESSION")
        extra = ["--sanitize"]
    outs = {}
    for banded in (False, True):
        monkeypatch.setattr(cli, "BANDED_MIN_PIXELS", 0 if banded else 1 << 40)
        out = tmp_path / f"o_{banded}.exr"
        assert lbf_main(["denoise", str(p), "-o", str(out), "--method", "cbf", "--tile", "64", *extra]) == 0
        err = capsys.readouterr().err
        assert ("read in bands" in err) == (banded and case != "nan"), err
        outs[banded] = out
    np.testing.assert_array_equal(exr.read_rgb(outs[True]), exr.read_rgb(outs[False]))
    assert exr.read_header(outs[True])["spp"] == exr.read_header(outs[False])["spp"]


def test_cli_banded_read_keeps_bad_input_errors(tmp_path, monkeypatch, capsys):
    from lbf.cli import main as lbf_main
    from lbf.inference import cli

    monkeypatch.setattr(cli, "BANDED_MIN_PIXELS", 0)
    bufs, _ = synthetic_buffers(150, 40, 4, seed=2)
    p = tmp_path / "in.exr"
    exr.write_buffers(p, bufs)
    header, planes = _planes(p)
    planes["world.mean.Y"][140, 3] = np.inf
    _write_with_library(p, header, planes, "NO_COMPRESSION")
    assert lbf_main(["denoise", str(p), "-o", str(tmp_path / "o.exr"), "--method", "cbf", "--tile", "64"]) == 2
    err = capsys.readouterr().err.strip()
    assert "1 NaN/Inf values in 1 channel(s): world.mean.Y (1)" in err and len(err.splitlines()) == 1
    planes["world.mean.Y"][140, 3] = 0.5
    planes["normal.var.Z"][145, 0] = -1.0
    _write_with_library(p, header, planes, "NO_COMPRESSION")
    assert lbf_main(["denoise", str(p), "-o", str(tmp_path / "o.exr"), "--method", "cbf", "--tile", "64"]) == 2
    assert "normal.var has negative values" in capsys.readouterr().err
    assert not (tmp_path / "o.exr").exists()
