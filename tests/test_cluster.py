"""Scale-out: the executor seam, datagen/render/evaluate on Ray, torchrun training.

Ray clusters here are throw-away nodes (bench/_ray_local.py) with one CPU each,
started and stopped by session id; nothing runs ``ray stop``. Single-node
checks keep Ray on 127.0.0.1 with RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0; the
two-node check builds two network namespaces joined by a veth pair with
addresses of its own (root only) and removes them afterwards.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from lbf import exr

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))


# ----------------------------------------------------------------- helpers

def _square(x: int) -> int:
    return x * x


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three is not allowed")
    return x


_INIT_CALLS: list[int] = []


def _count_init(tag: int) -> None:
    _INIT_CALLS.append(tag)


def _init_calls() -> int:
    return len(_INIT_CALLS)


def assert_same_dataset(a: Path, b: Path) -> int:
    """Every buffer, reference and per-sample file of dataset ``a`` equals ``b``'s bit for bit; returns files."""
    files = sorted((a / "scenes").rglob("*.exr"))
    assert files, f"{a}: no files"
    assert sorted(p.relative_to(b) for p in (b / "scenes").rglob("*.exr")) == [p.relative_to(a) for p in files]
    for f in files:
        g = b / f.relative_to(a)
        if f.name == "reference.exr":
            x, y = exr.read_reference(f), exr.read_reference(g)
            np.testing.assert_array_equal(x.mean, y.mean, err_msg=str(f))
            np.testing.assert_array_equal(x.var, y.var, err_msg=str(f))
            assert x.attributes["passes"] == y.attributes["passes"]
            continue
        rec = exr.samples_path(f).exists()
        assert exr.samples_path(g).exists() == rec
        x, y = exr.read_buffers(f, load_samples=rec), exr.read_buffers(g, load_samples=rec)
        for name, fs in x.features.items():
            for stat in ("mean", "var", "half0", "half1"):
                np.testing.assert_array_equal(getattr(fs, stat), getattr(y.features[name], stat),
                                              err_msg=f"{f} {name}.{stat}")
        if rec:
            np.testing.assert_array_equal(x.samples.data, y.samples.data, err_msg=f"{f} samples")
        assert x.attributes["seed"] == y.attributes["seed"]
    return len(files)


# ----------------------------------------------------------------- the executor seam (no Ray needed)

def test_local_executor_orders_and_raises():
    from lbf.executor import LocalExecutor

    with LocalExecutor(1) as ex:
        assert list(ex.map_ordered(_square, [(i,) for i in range(5)])) == [0, 1, 4, 9, 16]
        with pytest.raises(ValueError, match="three"):
            list(ex.as_completed(_fail_on_three, [(i,) for i in range(5)]))
    with LocalExecutor(2) as ex:
        got = dict(ex.as_completed(_square, [(i,) for i in range(7)]))
        assert got == {i: i * i for i in range(7)}
        assert list(ex.map_ordered(_square, [(i,) for i in range(7)])) == [i * i for i in range(7)]


def test_initializer_runs_once_per_process():
    from lbf.executor import LocalExecutor

    _INIT_CALLS.clear()
    with LocalExecutor(1, _count_init, (5,)) as ex:
        assert list(ex.map_ordered(_init_calls, [()] * 4)) == [1, 1, 1, 1]


def test_missing_ray_is_a_one_line_error(monkeypatch, tmp_path, capsys):
    from lbf.cli import main
    from lbf.errors import MissingExtraError
    from lbf.executor import make_executor

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(MissingExtraError, match=r"'cluster' extra.*pip install 'lbf\[cluster\]'"):
        make_executor(ray_address="auto")
    pytest.importorskip("mitsuba")
    rc = main(["datagen", "--out", str(tmp_path / "d"), "--scenes", "1", "--spp", "2", "--ref-spp", "4",
               "--res", "8", "8", "--no-progress", "--ray-address", "auto"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "lbf[cluster]" in err[0], err


_NO_RAY_SCRIPT = """
import sys
from lbf.cli import main
rc = main(sys.argv[1:])
print("LOADED=" + ",".join(sorted(m for m in ("ray", "torch", "mitsuba") if m in sys.modules)))
sys.exit(rc)
"""


def test_denoise_never_imports_ray(tmp_path):
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(24, 20, 4, seed=3)
    exr.write_buffers(tmp_path / "in.exr", bufs)
    res = subprocess.run([sys.executable, "-c", _NO_RAY_SCRIPT, "denoise", str(tmp_path / "in.exr"), "-o",
                          str(tmp_path / "o.exr"), "--method", "noisy", "-q"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "LOADED=\n" in res.stdout


class _Boom:
    """A method that always raises (registered as 'boom' by the evaluate test below)."""

    name = "boom"
    needs_samples = False

    def denoise(self, buffers):
        raise RuntimeError("kaboom from the test")


def test_evaluate_rows_as_tasks_match_local_and_keep_input_identity(tmp_path, monkeypatch):
    """--ray-address's path (lbf.evaluate.cluster) on an in-process executor: same rows, digests and
    failures as a local run; cached outputs are reused only for the same input bytes."""
    import lbf.executor
    from lbf import methods as methods_mod
    from lbf.evaluate.config import EvaluateConfig
    from lbf.evaluate.runner import run_evaluation
    from lbf.executor import LocalExecutor
    from lbf.synthetic import synthetic_buffers, write_synthetic_dataset

    monkeypatch.setitem(methods_mod.METHODS, "boom", f"{__name__}:_Boom")
    asked: list[str | None] = []

    def in_process(workers=1, ray_address=None, *args, **kwargs):
        asked.append(ray_address)
        return LocalExecutor(1)

    monkeypatch.setattr(lbf.executor, "make_executor", in_process)
    data = tmp_path / "data"
    manifest = write_synthetic_dataset(data, scenes=2, size=16, spp_levels=(4,))

    def cfg(out: Path, ray: str = "") -> EvaluateConfig:
        return EvaluateConfig(data=str(data), out=str(out), methods=("noisy", "boom"), spp=(4,), border=1,
                              progress=False, equal_time=False, warmup=False, ray_address=ray)

    a = {r.key: r for r in run_evaluation(cfg(tmp_path / "local")).rows}
    b = {r.key: r for r in run_evaluation(cfg(tmp_path / "ray", "fake:1")).rows}
    assert asked == ["fake:1"]
    assert set(a) == set(b) and len(a) == 4
    for k in a:
        assert (b[k].status, b[k].relmse, b[k].input_sha256, b[k].dataset) == \
            (a[k].status, a[k].relmse, a[k].input_sha256, a[k].dataset), k
        assert len(b[k].input_sha256) == len(b[k].dataset) == 16
    key = ("0000_synthetic", 4, "noisy")
    assert b[key].status == "ok" and b[("0000_synthetic", 4, "boom")].status == "failed"
    assert "kaboom from the test" in b[("0000_synthetic", 4, "boom")].error
    # results.csv lost: the outputs cached for these very inputs are scored without a task
    (tmp_path / "ray" / "results.csv").unlink()
    again = {r.key: r for r in run_evaluation(cfg(tmp_path / "ray", "fake:1")).rows}
    assert again[key].note == "output reused from the cache" and again[key].relmse == b[key].relmse
    # another input file under the same name: its cached output is not reused, the row is recomputed
    bufs, _ref = synthetic_buffers(16, 16, 4, noise=0.5, seed=999)
    exr.write_buffers(manifest.scenes[0].buffer_path(4), bufs)
    new = {r.key: r for r in run_evaluation(cfg(tmp_path / "ray", "fake:1")).rows}
    assert new[key].status == "ok" and new[key].note == ""
    assert new[key].input_sha256 != b[key].input_sha256 and new[key].relmse != b[key].relmse
    assert new[("0001_synthetic", 4, "noisy")].input_sha256 == b[("0001_synthetic", 4, "noisy")].input_sha256


def test_evaluate_as_tasks_gives_the_model_to_the_network_methods_only(tmp_path, monkeypatch):
    """With --model, the task path passes the model to lbf / lbf-select and to no other method (noisy has no
    model option: it failed with a TypeError before)."""
    import lbf.executor
    from lbf.evaluate.config import EvaluateConfig
    from lbf.evaluate.runner import run_evaluation
    from lbf.executor import LocalExecutor
    from lbf.inference.method import DEFAULT_MODEL
    from lbf.synthetic import write_synthetic_dataset

    monkeypatch.setattr(lbf.executor, "make_executor", lambda workers=1, ray_address=None, *a, **k: LocalExecutor(1))
    data = tmp_path / "data"
    write_synthetic_dataset(data, scenes=1, size=16, spp_levels=(4,))
    cfg = EvaluateConfig(data=str(data), out=str(tmp_path / "out"), methods=("noisy", "lbf-select"), spp=(4,),
                         border=1, progress=False, equal_time=False, warmup=False, ray_address="fake:1",
                         model=str(DEFAULT_MODEL))
    rows = {r.method: r for r in run_evaluation(cfg).rows}
    assert rows["noisy"].status == "ok", rows["noisy"].error
    assert rows["lbf-select"].status == "ok", rows["lbf-select"].error


# ----------------------------------------------------------------- rank-aware sampling (no process group)

def test_rank_shares_are_disjoint_and_weights_give_the_global_mean(rng):
    from lbf.train.distributed import DistContext

    n = 11
    per_pixel = rng.random(n)
    for world in (1, 2, 3, 4):
        ctxs = [DistContext(rank=r, world_size=world) for r in range(world)]
        slots = np.concatenate([np.arange(n)[c.share(n)] for c in ctxs])
        assert sorted(slots.tolist()) == list(range(n))  # disjoint, and together the whole draw
        # DDP averages the ranks' gradients: the mean of the weighted rank losses is the global mean
        mean = np.mean([per_pixel[c.share(n)].mean() * c.loss_weight(n) for c in ctxs])
        assert mean == pytest.approx(per_pixel.mean(), rel=1e-12)
    assert DistContext().loss_weight(n) == 1.0


def test_world_size_flag_must_match():
    from lbf.errors import UsageError
    from lbf.train.config import TrainConfig
    from lbf.train.distributed import DistContext, setup_from_env, with_world_size

    assert setup_from_env({}) == DistContext()
    assert with_world_size(TrainConfig(), DistContext()).world_size == 1
    with pytest.raises(UsageError, match="torchrun --nproc-per-node 2"):
        with_world_size(TrainConfig(world_size=2), DistContext())


# ----------------------------------------------------------------- reference passes as tasks (local)

def test_reference_pass_groups_merge_to_the_single_render(mitsuba_variant):
    from lbf.datagen import renderer
    from lbf.datagen.scenes import make_scene
    import mitsuba as mi

    spec = make_scene("motion", 11, 12, 10)
    scene = mi.load_dict(spec.scene_dict)
    set_time = spec.make_set_time(scene)
    kw = dict(max_depth=4, pass_spp=16, set_time=set_time, time_strata=spec.time_strata)
    whole = renderer.render_reference(scene, 64, 5, progress=False, **kw)
    plan = renderer.reference_plan(64, 5, pass_spp=16, time_strata=spec.time_strata, timed=True)
    assert len(plan) >= 4
    # out of order, in groups of two and one: the merge restores the pass order
    groups = [tuple(range(2, len(plan))), (0,), (1,)]
    parts = {g[0]: renderer.render_reference_passes(scene, 64, 5, g, **kw) for g in groups}
    chunks = [c for k in sorted(parts) for c in parts[k]]
    merged = renderer.merge_reference(12, 10, 64, chunks, {})
    np.testing.assert_array_equal(merged.mean, whole.mean)
    np.testing.assert_array_equal(merged.var, whole.var)
    with pytest.raises(ValueError, match="expected 64"):
        renderer.merge_reference(12, 10, 64, chunks[1:], {})


def _datagen_args(out: Path, *extra: str) -> list[str]:
    return ["datagen", "--out", str(out), "--scenes", "2", "--spp", "2", "4", "--ref-spp", "256",
            "--res", "12", "10", "--seed", "3", "--samples-spp", "4", "--families", "motion", "glass",
            "--max-depth", "4", "--no-progress", *extra]


@pytest.fixture(scope="module")
def local_dataset(tmp_path_factory):
    """The reference dataset of the cluster tests, rendered in this process (one task per reference)."""
    pytest.importorskip("mitsuba")
    from lbf.cli import main

    out = tmp_path_factory.mktemp("local") / "ds"
    assert main(_datagen_args(out, "--ref-task-spp", "0")) == 0
    return out


@pytest.mark.slow
def test_datagen_pool_with_split_references_is_identical(local_dataset, tmp_path):
    from lbf.cli import main

    out = tmp_path / "pool"
    assert main(_datagen_args(out, "--workers", "2", "--ref-task-spp", "128")) == 0
    assert assert_same_dataset(local_dataset, out) == 6


# ----------------------------------------------------------------- Ray, one node on loopback

def _have_ray() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None  # not imported here: drivers run in subprocesses


needs_ray = pytest.mark.skipif(not _have_ray(), reason="ray is not installed (pip install 'lbf[cluster]')")


@pytest.fixture
def ray_head(tmp_path):
    """A one-CPU Ray head on 127.0.0.1 (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0), stopped by session id."""
    from _ray_local import RayNode, make_token, ray_env

    env = ray_env(make_token(tmp_path), single_node_loopback=True)
    node = RayNode(env, num_cpus=1)
    try:
        node.wait_ready()
        yield node, env
    finally:
        node.stop()
        assert not [p for p in node.pids() if not _is_zombie(p)], "Ray processes left running"


def _is_zombie(pid: int) -> bool:
    from _ray_local import _zombie

    return _zombie(pid)


@needs_ray
@pytest.mark.slow
def test_datagen_on_ray_is_identical_and_survives_a_killed_worker(ray_head, local_dataset, tmp_path):
    node, env = ray_head
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "lbf", *_datagen_args(out, "--ray-address", f"127.0.0.1:{node.port}",
                                                       "--ref-task-spp", "128")]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = []
    try:
        deadline = time.time() + 240
        while not killed and proc.poll() is None and time.time() < deadline:
            busy = node.task_worker_pids()
            if busy:  # a worker is in the middle of a render task: kill it
                time.sleep(0.3)
                for pid in node.task_worker_pids():
                    os.kill(pid, 9)
                    killed.append(pid)
            time.sleep(0.1)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr[-2000:]
    assert killed, "no task was running to be killed: nothing was tested"
    assert "6 items rendered" in stdout
    assert assert_same_dataset(local_dataset, out) == 6
    from lbf.dataset import load_manifest

    manifest = load_manifest(out)
    assert manifest.extra["complete"] is True and manifest.config["ray_address"].endswith(str(node.port))
    # resumable as before: a rerun (locally) validates and skips every file
    from lbf.cli import main

    assert main(_datagen_args(out)) == 0


@needs_ray
@pytest.mark.slow
def test_evaluate_and_render_on_ray_match_local(ray_head, local_dataset, tmp_path):
    from lbf.evaluate.results import read_results

    node, env = ray_head
    addr = f"127.0.0.1:{node.port}"
    common = ["evaluate", "--data", str(local_dataset), "--methods", "nlm", "noisy", "--spp", "2", "4",
              "--border", "1", "--no-progress", "--equal-time-peer", "nlm"]
    local = subprocess.run([sys.executable, "-m", "lbf", *common, "--out", str(tmp_path / "local")],
                           env=env, capture_output=True, text=True, timeout=600)
    assert local.returncode == 0, local.stderr[-2000:]
    remote = subprocess.run([sys.executable, "-m", "lbf", *common, "--out", str(tmp_path / "ray"),
                             "--ray-address", addr], env=env, capture_output=True, text=True, timeout=600)
    assert remote.returncode == 0, remote.stderr[-2000:]
    a = {r.key: r for r in read_results(tmp_path / "local" / "results.csv")}
    b = {r.key: r for r in read_results(tmp_path / "ray" / "results.csv")}
    assert set(a) == set(b) and len(a) == 2 * 2 * 3  # scenes x spp x (nlm, noisy, equal_time)
    for k in a:
        assert a[k].status == b[k].status == "ok", (k, b[k].error)
        assert a[k].input_sha256 == b[k].input_sha256 != "" and a[k].dataset == b[k].dataset != "", k
        if k[2] != "equal_time":  # its spp comes from the measured wall time; the others must agree exactly
            assert a[k].relmse == b[k].relmse and a[k].ssim == b[k].ssim, k  # same pixels, same scores
    # lbf render: the reference's passes as Ray tasks give the single-process pixels
    scene = tmp_path / "scene.xml"
    scene.write_text(_SCENE_XML)
    base = ["render", str(scene), "--spp", "2", "--out", str(tmp_path / "n.exr"), "--res", "12", "10", "--force",
            "--ref-spp", "384", "--ref-pass-spp", "64", "--no-progress"]
    one = subprocess.run([sys.executable, "-m", "lbf", *base, "--ref-out", str(tmp_path / "r1.exr")],
                         env=env, capture_output=True, text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]
    many = subprocess.run([sys.executable, "-m", "lbf", *base, "--ref-out", str(tmp_path / "r2.exr"),
                           "--ray-address", addr, "--ref-task-spp", "128"],
                          env=env, capture_output=True, text=True, timeout=600)
    assert many.returncode == 0, many.stderr[-2000:]
    r1, r2 = exr.read_reference(tmp_path / "r1.exr"), exr.read_reference(tmp_path / "r2.exr")
    np.testing.assert_array_equal(r1.mean, r2.mean)
    np.testing.assert_array_equal(r1.var, r2.var)
    assert r1.attributes["passes"] == r2.attributes["passes"] == 6


_SCENE_XML = """<scene version="3.0.0">
  <sensor type="perspective">
    <float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="12"/><integer name="height" value="10"/></film>
  </sensor>
  <emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>
  <shape type="sphere"><bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.3, 0.2"/></bsdf></shape>
</scene>
"""


_RAY_EXECUTOR_SCRIPT = """
import operator, sys
from lbf.executor import RayExecutor
ex = RayExecutor(sys.argv[1])
assert ex.parallelism == 1, ex.parallelism
assert list(ex.map_ordered(operator.mul, [(i, i) for i in range(6)])) == [0, 1, 4, 9, 16, 25]
try:
    list(ex.as_completed(int, [("1",), ("x",), ("3",)]))
    raise SystemExit("no error raised")
except ValueError as exc:  # the task's own exception, re-raised in the driver
    assert "invalid literal" in str(exc)
ex.close()
print("OK")
"""


@needs_ray
@pytest.mark.slow  # ~20 s here: 12 s to start the head under load, 3 s to connect and run
def test_ray_executor_runs_tasks_on_a_local_node(ray_head):
    """The executor seam on a real one-node loopback Ray cluster: order, and a task's error re-raised.

    The driver runs in a subprocess: Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER when it is imported,
    and functions must be importable by the workers (test modules are not)."""
    node, env = ray_head
    res = subprocess.run([sys.executable, "-c", _RAY_EXECUTOR_SCRIPT, f"127.0.0.1:{node.port}"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-2000:]


# ----------------------------------------------------------------- Ray, two nodes in network namespaces

def _can_make_netns() -> str | None:
    """None when this process may create network namespaces, else the reason it may not."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2)"
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


@needs_ray
@pytest.mark.slow
@pytest.mark.skipif(_can_make_netns() is not None, reason=str(_can_make_netns()))
def test_two_node_cluster_in_network_namespaces(local_dataset, tmp_path):
    """Head in namespace A (10.213.x.1), worker in B (x.2), driver in A: pixel-identical, a killed worker
    costs only its task, and both nodes ran tasks."""
    from _ray_local import RayNode, make_token, ray_env

    tag = uuid.uuid4().hex[:6]
    ns_a, ns_b = f"lbfA{tag}", f"lbfB{tag}"
    veth_a, veth_b = f"lbfa{tag}", f"lbfb{tag}"
    subnet = 100 + int(tag[:2], 16) % 100  # 10.213.<subnet>.0/24, unlikely to clash with a parallel run
    ip_a, ip_b = f"10.213.{subnet}.1", f"10.213.{subnet}.2"
    env = ray_env(make_token(tmp_path))
    nodes: list[RayNode] = []
    made: list[str] = []
    try:
        for ns in (ns_a, ns_b):
            _ip("netns", "add", ns)
            made.append(ns)
        _ip("link", "add", veth_a, "type", "veth", "peer", "name", veth_b)
        _ip("link", "set", veth_a, "netns", ns_a)
        _ip("link", "set", veth_b, "netns", ns_b)
        for ns, dev, addr in ((ns_a, veth_a, ip_a), (ns_b, veth_b, ip_b)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        head = RayNode(env, num_cpus=1, node_ip=ip_a, port=6379, prefix=["ip", "netns", "exec", ns_a])
        nodes.append(head)
        head.wait_ready()
        worker = RayNode(env, num_cpus=1, node_ip=ip_b, address=f"{ip_a}:6379",
                         prefix=["ip", "netns", "exec", ns_b])
        nodes.append(worker)
        worker.wait_ready()
        out = tmp_path / "two"
        cmd = ["ip", "netns", "exec", ns_a, sys.executable, "-m", "lbf",
               *_datagen_args(out, "--ray-address", f"{ip_a}:6379", "--ref-task-spp", "128")]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ran_on = {"head": False, "worker": False}
        killed = []
        try:
            deadline = time.time() + 400
            while proc.poll() is None and time.time() < deadline:
                on_head, on_worker = head.task_worker_pids(), worker.task_worker_pids()
                ran_on["head"] |= bool(on_head)
                ran_on["worker"] |= bool(on_worker)
                if on_worker and not killed:
                    time.sleep(0.3)
                    for pid in worker.task_worker_pids():
                        os.kill(pid, 9)
                        killed.append(pid)
                time.sleep(0.1)
            stdout, stderr = proc.communicate(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0, stderr[-2000:]
        assert killed, f"no task ran on the worker node to be killed (seen running: {ran_on})"
        assert ran_on == {"head": True, "worker": True}, ran_on
        assert assert_same_dataset(local_dataset, out) == 6
    finally:
        for node in reversed(nodes):
            node.stop()
        for ns in made:
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True, timeout=30)
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert ns_a not in left and ns_b not in left


# ----------------------------------------------------------------- torchrun

@pytest.fixture(scope="module")
def train_data(tmp_path_factory):
    pytest.importorskip("torch")
    from lbf.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("train_data")
    write_synthetic_dataset(root, scenes=3, size=16, spp_levels=(4, 8))
    return root


def _train_args(data: Path, out: Path, epochs: int) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), "--spp", "4", "8", "--val-scenes", "1",
            "--epochs", str(epochs), "--steps-per-epoch", "3", "--batch-pixels", "64", "--images-per-batch", "2",
            "--radius", "3", "--seed", "7", "--no-progress", "--threads", "1",
            "--lr-schedule", "constant"]  # the resume step raises --epochs, which would stretch a cosine schedule


def _torchrun(nproc: int, args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, MASTER_ADDR="127.0.0.1", GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
           "-m", "lbf", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, start_new_session=True)


@pytest.mark.slow
def test_torchrun_two_ranks_trains_records_world_size_and_resumes(train_data, tmp_path):
    import torch

    from lbf.train.loop import load_checkpoint

    run = tmp_path / "run"
    res = _torchrun(2, _train_args(train_data, run, epochs=1))
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
    assert load_checkpoint(run / "checkpoints" / "last.pt")["train_config"]["world_size"] == 2
    assert res.stdout.count('"best_val_relmse"') == 1  # rank 0 alone reports
    # resume at another world size (plain lbf train = 1 process) for a second epoch
    from lbf.cli import main

    assert main(_train_args(train_data, run, epochs=2)) == 0
    rows = (run / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]
    assert json.loads((run / "config.json").read_text())["world_size"] == 1
    # the two ranks drew disjoint slices of the one-process global batch: same weights up to rounding
    plain = tmp_path / "plain"
    assert main(_train_args(train_data, plain, epochs=2)) == 0
    a = load_checkpoint(run / "checkpoints" / "last.pt")["state_dict"]
    b = load_checkpoint(plain / "checkpoints" / "last.pt")["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_torchrun_world_size_one_equals_plain_train(train_data, tmp_path):
    import torch

    from lbf.cli import main
    from lbf.train.loop import load_checkpoint

    res = _torchrun(1, _train_args(train_data, tmp_path / "one", epochs=1))
    assert res.returncode == 0, res.stderr[-3000:]
    assert main(_train_args(train_data, tmp_path / "plain", epochs=1)) == 0
    a = load_checkpoint(tmp_path / "one" / "checkpoints" / "last.pt")["state_dict"]
    b = load_checkpoint(tmp_path / "plain" / "checkpoints" / "last.pt")["state_dict"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.slow
def test_render_reference_passes_in_a_local_pool_match_one_process(mitsuba_variant, tmp_path):
    from lbf.cli import main

    scene = tmp_path / "scene.xml"
    scene.write_text(_SCENE_XML)
    base = ["render", str(scene), "--spp", "2", "--out", str(tmp_path / "n.exr"), "--force", "--ref-spp", "256",
            "--ref-pass-spp", "32", "--no-progress"]
    assert main([*base, "--ref-out", str(tmp_path / "r1.exr")]) == 0
    assert main([*base, "--ref-out", str(tmp_path / "r2.exr"), "--workers", "2", "--ref-task-spp", "64"]) == 0
    r1, r2 = exr.read_reference(tmp_path / "r1.exr"), exr.read_reference(tmp_path / "r2.exr")
    np.testing.assert_array_equal(r1.mean, r2.mean)
    np.testing.assert_array_equal(r1.var, r2.var)
    assert r1.attributes["passes"] == r2.attributes["passes"] == 8
