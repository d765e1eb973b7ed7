"""`lbf datagen`: tiny dataset end to end, resumption after an interruption, corrupt files, refused configs."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from lbf.cli import main as lbf_main
from lbf.config import ConfigMismatch
from lbf.datagen import datagen
from lbf.datagen.datagen import DatagenConfig, DatagenError, generate
from lbf import exr
from lbf.dataset import load_manifest
from lbf.errors import UsageError

TINY = dict(scenes=2, spp=(2, 4), ref_spp=16, res=(20, 16), seed=3, families=("motion", "glass"),
            samples_spp=(4,), progress=False)


def _cfg(out: Path, **kw) -> DatagenConfig:
    return DatagenConfig(out=str(out), **{**TINY, **kw})


class _Interrupt(Exception):
    pass


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted((root / "scenes").rglob("*")) if p.is_file()}


def test_tiny_dataset_end_to_end(tmp_path, mitsuba_variant):
    out = tmp_path / "ds"
    summary = generate(_cfg(out))
    assert summary.rendered == 6 and summary.skipped == 0
    m = load_manifest(out)
    assert [s.id for s in m.scenes] == ["0000_motion", "0001_glass"]
    assert m.extra["complete"] is True
    assert m.versions["mitsuba"] and m.versions["drjit"] and m.versions["variant"] == mitsuba_variant
    assert m.config["spp"] == [2, 4] and m.config["ref_spp"] == 16 and m.config["res"] == [20, 16]
    seeds = set()
    for s in m.scenes:
        assert s.spp == [2, 4] and s.ref_spp == 16
        assert set(s.timings) == {"reference", "spp2", "spp4"} and all(t > 0 for t in s.timings.values())
        assert s.params["family"] == s.family and s.params["seed"] == s.seed
        assert s.seed == datagen.scene_seed(3, int(s.id[:4]))
        seeds.add(s.seed)
        ref = exr.read_reference(s.reference_path)
        assert ref.spp == 16 and ref.mean.shape == (16, 20, 3)
        for spp in (2, 4):
            buf = exr.read_buffers(s.buffer_path(spp), load_samples=(spp == 4))
            assert buf.spp == spp and (buf.height, buf.width) == (16, 20)
            assert buf.attributes["scene_id"] == s.id
            if spp == 4:
                assert buf.samples.data.shape[:3] == (16, 20, 4)
        # per-sample records only where asked for (disk use)
        assert not exr.samples_path(s.buffer_path(2)).exists()
        assert exr.samples_path(s.buffer_path(4)).exists()
    assert len(seeds) == 2
    assert m.scene("0000_motion").params["time_strata"] > 1
    assert m.scene("0001_glass").params["time_strata"] == 1
    # same config again: everything is skipped, nothing is touched
    before = _mtimes(out)
    again = generate(_cfg(out, workers=2))  # workers may differ on resumption
    assert again.rendered == 0 and again.skipped == 6
    assert _mtimes(out) == before


def test_resume_after_interruption_and_truncated_file(tmp_path, mitsuba_variant):
    out = tmp_path / "ds"
    cfg = _cfg(out, families=("textured",))
    seen = []

    def stop_after_two(msg):
        seen.append(msg["item"])
        if len(seen) == 2:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        generate(cfg, on_item=stop_after_two)
    m = load_manifest(out)
    assert m.extra["complete"] is False
    assert [s.id for s in m.scenes] == ["0000_textured"]
    first = m.scenes[0]
    assert first.spp == [2] and set(first.timings) == {"reference", "spp2"}  # reference first, then 2 spp
    assert not first.buffer_path(4).exists()
    assert not list(out.rglob(".*.exr")) and not list(out.rglob("*.tmp"))  # no partial files left
    before = _mtimes(out)

    summary = generate(cfg)
    assert summary.skipped == 2 and summary.rendered == 4
    m2 = load_manifest(out)
    assert m2.extra["complete"] is True
    assert m2.scene("0000_textured").timings["reference"] == first.timings["reference"]
    assert m2.scene("0000_textured").timings["spp2"] == first.timings["spp2"]
    after = _mtimes(out)
    assert all(after[k] == v for k, v in before.items()), "finished items were re-rendered"

    # truncate one buffer file and delete a per-sample sidecar: both items are re-rendered, nothing else
    victim = m2.scene("0001_textured").buffer_path(2)
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    sidecar = exr.samples_path(m2.scene("0000_textured").buffer_path(4))
    sidecar.unlink()
    before = _mtimes(out)
    summary = generate(cfg)
    assert summary.rendered == 2 and summary.skipped == 4
    exr.read_buffers(victim)  # readable again
    exr.read_buffers(m2.scene("0000_textured").buffer_path(4), load_samples=True)
    after = _mtimes(out)
    changed = {k for k in after if after[k] != before.get(k)}
    assert changed == {"scenes/0001_textured/spp0002.exr", "scenes/0000_textured/spp0004.exr",
                       "scenes/0000_textured/spp0004.samples.npz"}
    assert load_manifest(out).extra["complete"] is True


def test_config_mismatch_refused(tmp_path, mitsuba_variant, capsys):
    out = tmp_path / "ds"
    generate(_cfg(out, scenes=1, spp=(2,), families=("envmap",), samples_spp=(0,)))
    manifest_before = (out / "manifest.json").read_text()
    with pytest.raises(ConfigMismatch, match="other settings.*ref_spp: saved 16, given 32"):
        generate(_cfg(out, scenes=1, spp=(2,), families=("envmap",), samples_spp=(0,), ref_spp=32))
    rc = lbf_main(["datagen", "--out", str(out), "--scenes", "1", "--spp", "2", "--ref-spp", "16", "--res", "20", "16",
                       "--seed", "4", "--families", "envmap", "--samples-spp", "0", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "other settings" in err and "seed: saved 3, given 4" in err
    assert len(err.strip().splitlines()) == 1
    assert (out / "manifest.json").read_text() == manifest_before


def test_folder_lock(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "ds"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / datagen.LOCK_NAME).write_text(f"{holder.pid}\n")
        with pytest.raises(DatagenError, match=f"another 'lbf datagen' \\(pid {holder.pid}\\)"):
            generate(_cfg(out))
        assert (out / datagen.LOCK_NAME).exists()  # someone else's lock is left alone
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone: its stale lock is taken over, and released afterwards
    with datagen.folder_lock(out):
        assert (out / datagen.LOCK_NAME).read_text().strip() == str(os.getpid())
    assert not (out / datagen.LOCK_NAME).exists()


def test_foreign_folder_refused(tmp_path):
    (tmp_path / "scenes" / "x").mkdir(parents=True)
    with pytest.raises(DatagenError, match="no manifest.json"):
        generate(_cfg(tmp_path))


@pytest.mark.parametrize("args, message", [
    (["--spp", "3", "4"], "even spp"),
    (["--spp", "4", "4"], "repeated"),
    (["--ref-spp", "1"], "--ref-spp"),
    (["--res", "16"], "--res"),
    (["--scenes", "0"], "--scenes"),
    (["--workers", "0"], "--workers"),
    (["--spp", "4", "8", "--samples-spp", "16"], "not among --spp"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, args, message):
    rc = lbf_main(["datagen", "--out", str(tmp_path / "ds"), *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ds").exists()


def test_default_samples_spp_only_where_it_fits(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(datagen, "generate",
                        lambda cfg, log=None: seen.append(cfg) or (_ for _ in ()).throw(DatagenError("x")))
    assert lbf_main(["datagen", "--out", str(tmp_path), "--spp", "2", "4"]) == 2
    assert lbf_main(["datagen", "--out", str(tmp_path), "--spp", "4", "8"]) == 2
    assert [c.samples_spp for c in seen] == [(0,), (8,)]
    assert seen[0].record_spp == () and seen[1].record_spp == (8,)


def test_unknown_family_is_argparse_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        datagen.main(["--out", str(tmp_path / "ds"), "--families", "nope"])
    assert exc.value.code == 2


def test_seeds_are_distinct_and_stable():
    cfg = DatagenConfig(scenes=16, seed=0)
    plans = [datagen.scene_plan(cfg, i) for i in range(16)]
    assert len({p[2] for p in plans}) == 16
    n = len(cfg.families)
    assert [p[1] for p in plans[:n]] == list(cfg.families)
    assert plans[n + 1][0] == f"{n + 1:04d}_soft_shadows"
    s = plans[0][2]
    items = [datagen.item_seed(s, it) for it in ("reference", 2, 4, 8)]
    assert len(set(items)) == 4
    assert datagen.scene_seed(0, 0) == s  # a pure function of (dataset seed, index)
    assert datagen.scene_seed(1, 0) != s


@pytest.mark.slow
def test_cli_subprocess_killed_then_resumed(tmp_path, mitsuba_variant):
    """A real `lbf datagen` process killed mid-run leaves a consistent folder; the rerun completes it."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "lbf", "datagen", "--out", str(out), "--scenes", "3", "--spp", "2", "4",
           "--ref-spp", "256", "--res", "32", "32", "--seed", "5", "--samples-spp", "4", "--no-progress",
           "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 300
    try:
        while time.time() < deadline:
            if (out / "manifest.json").exists() and load_manifest(out).scenes:
                break
            if proc.poll() is not None:
                break
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    m = load_manifest(out)
    assert m.extra["complete"] is False, "the run finished before it was killed: nothing was tested"
    for s in m.scenes:  # every listed file is readable
        exr.read_reference(s.reference_path)
        for spp in s.spp:
            exr.read_buffers(s.buffer_path(spp))
    rc = subprocess.call(cmd[:-2] + ["--workers", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert rc == 0
    m = load_manifest(out)
    assert m.extra["complete"] is True and len(m.scenes) == 3
    assert json.loads((out / "manifest.json").read_text())["config"]["workers"] == 1
    assert np.isfinite(exr.read_reference(m.scenes[0].reference_path).mean).all()


def test_references_from_copies_references_and_renders_only_levels(tmp_path, mitsuba_variant):
    src = tmp_path / "src"
    generate(_cfg(src, spp=(2,), samples_spp=(0,)))
    out = tmp_path / "new"
    cfg = _cfg(out, spp=(4,), samples_spp=(0,), references_from=str(src))
    summary = generate(cfg)
    assert summary.rendered == 2  # one level per scene; no reference rendered
    m, ms = load_manifest(out), load_manifest(src)
    assert m.extra["complete"] is True and m.config["references_from"] == str(src)
    for s, t in zip(m.scenes, ms.scenes):
        assert s.id == t.id and s.seed == t.seed and s.spp == [4]
        assert s.reference_path.read_bytes() == t.reference_path.read_bytes()
        assert s.ref_spp == t.ref_spp == 16
        assert s.reference["copied_from"] == str(t.reference_path)
        assert s.params["time_strata"] == t.params["time_strata"]
        assert s.params["item_seeds"] == {"reference": t.params["item_seeds"]["reference"],
                                          "spp4": datagen.item_seed(s.seed, 4)}
        assert "reference" not in s.timings and "spp4" in s.timings
        assert exr.read_buffers(s.buffer_path(4)).spp == 4
    assert not (src / "scenes" / "0000_motion" / "spp0004.exr").exists()  # the source is left as it was
    again = generate(cfg)
    assert again.rendered == 0 and again.skipped == 4
    assert load_manifest(out).scenes[0].reference["copied_from"] == str(ms.scenes[0].reference_path)


def test_noise_seed_renders_another_realisation_of_the_same_scenes(tmp_path, mitsuba_variant):
    src = tmp_path / "src"
    generate(_cfg(src, spp=(2,), samples_spp=(0,)))
    out = tmp_path / "x"
    generate(_cfg(out, spp=(2,), samples_spp=(0,), references_from=str(src), noise_seed=1))
    m, ms = load_manifest(out), load_manifest(src)
    assert m.config["noise_seed"] == 1 and ms.config["noise_seed"] == 0
    for s, t in zip(m.scenes, ms.scenes):
        assert s.id == t.id and s.seed == t.seed and s.params["item_seeds"]["spp2"] == datagen.item_seed(s.seed, 2, 1)
        assert s.params["item_seeds"]["spp2"] != t.params["item_seeds"]["spp2"]
        a, b = exr.read_buffers(s.buffer_path(2)), exr.read_buffers(t.buffer_path(2))
        assert a.color.shape == b.color.shape and not np.array_equal(a.color, b.color)  # other samples
        assert s.reference_path.read_bytes() == t.reference_path.read_bytes()
    assert datagen.item_seed(7, "reference", 3) == datagen.item_seed(7, "reference")
    with pytest.raises(UsageError, match="--noise-seed"):
        _cfg(tmp_path / "bad", noise_seed=-1).validate()


def test_references_from_refuses_other_scenes(tmp_path, mitsuba_variant):
    src = tmp_path / "src"
    generate(_cfg(src, spp=(2,), samples_spp=(0,), scenes=1))
    with pytest.raises(DatagenError, match="--seed is 3, this run's is 4"):
        generate(_cfg(tmp_path / "a", spp=(4,), samples_spp=(0,), seed=4, references_from=str(src)))
    with pytest.raises(DatagenError, match="no scene 0001_glass"):
        generate(_cfg(tmp_path / "b", spp=(4,), samples_spp=(0,), references_from=str(src)))
    with pytest.raises(DatagenError, match="no manifest.json"):
        generate(_cfg(tmp_path / "c", spp=(4,), samples_spp=(0,), references_from=str(tmp_path / "none")))
    rc = lbf_main(["datagen", "--out", str(src), "--references-from", str(src), "--no-progress"])
    assert rc == 2
