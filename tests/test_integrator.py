"""The lbf_features integrator and lbf.datagen.renderer: colour against Mitsuba's path, feature sanity."""
from __future__ import annotations

import numpy as np
import pytest

from lbf import channels as ch
from lbf.buffers import BufferError
from lbf.stats import stats_from_samples


# ------------------------------------------------------------------ scenes

def _cornell(mi, size: int):
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=size, height=size, rfilter={"type": "box"})
    return mi.load_dict(d)


SPHERE_GLASS = (-0.7, 0.5, 0.0)
SPHERE_GOLD = (0.7, 0.5, 0.0)
FLOOR_RGB = (0.2, 0.4, 0.6)


def _materials(mi, width: int, height: int, thinlens: bool = False):
    """Open scene: diffuse floor, smooth glass and rough gold spheres, a plastic cube, an area light.
    The top of the image sees the empty sky (escaped rays)."""
    T = mi.ScalarTransform4f
    sensor = {"type": "thinlens", "aperture_radius": 0.1, "focus_distance": 4.0} if thinlens else \
        {"type": "perspective"}
    sensor.update(fov=50.0, to_world=T().look_at(origin=[0, 1.2, 4.0], target=[0, 0.5, 0], up=[0, 1, 0]),
                  film={"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}})
    return mi.load_dict({
        "type": "scene",
        "sensor": sensor,
        "floor": {"type": "rectangle", "to_world": T().scale([4, 4, 4]).rotate([1, 0, 0], -90),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(FLOOR_RGB)}}},
        "glass": {"type": "sphere", "center": list(SPHERE_GLASS), "radius": 0.5, "bsdf": {"type": "dielectric"}},
        "gold": {"type": "sphere", "center": list(SPHERE_GOLD), "radius": 0.5,
                 "bsdf": {"type": "roughconductor", "material": "Au", "alpha": 0.2}},
        "cube": {"type": "cube", "to_world": T().translate([0, 0.25, -1.2]).scale(0.25),
                 "bsdf": {"type": "roughplastic", "diffuse_reflectance": {"type": "rgb", "value": [0.7, 0.2, 0.1]}}},
        "light": {"type": "rectangle", "to_world": T().translate([0, 3, 1]).rotate([1, 0, 0], 90).scale(0.7),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [8.0, 8.0, 8.0]}}},
    })


@pytest.fixture
def mi(mitsuba_variant):
    import mitsuba

    import lbf.datagen.integrator  # noqa: F401  (registers lbf_features)

    return mitsuba


# ------------------------------------------------------------------ colour vs Mitsuba's path

def _path_mean_var(mi, scene, spp: int, passes: int, max_depth: int):
    """Mitsuba's own path tracer: per-pixel mean and variance of the mean from independent passes."""
    integ = mi.load_dict({"type": "path", "max_depth": max_depth})
    imgs = np.stack([np.array(mi.render(scene, integrator=integ, spp=spp, seed=1000 + p), dtype=np.float64)[..., :3]
                     for p in range(passes)])
    return imgs.mean(0), imgs.var(0, ddof=1) / passes


def _block_z(mean_a, var_a, mean_b, var_b, block: int) -> np.ndarray:
    """z-scores of the difference of block means (block x block pixels, per channel).

    Blocks where both sides are noise-free (constant sky) must agree to float precision and are left out."""
    h, w, c = mean_a.shape

    def blocks(x):
        return x[: h // block * block, : w // block * block].reshape(h // block, block, w // block, block, c)

    n = block * block
    da = blocks(mean_a).mean((1, 3)) - blocks(mean_b).mean((1, 3))
    va = (blocks(var_a).sum((1, 3)) + blocks(var_b).sum((1, 3))) / (n * n)
    scale = np.maximum(np.abs(blocks(mean_a).mean((1, 3))), 1.0)
    noiseless = np.sqrt(va) <= 1e-6 * scale  # constant colour: variance is float rounding only
    assert (np.abs(da[noiseless]) <= 1e-6 * scale[noiseless]).all(), "noise-free blocks differ"
    return (da[~noiseless] / np.sqrt(va[~noiseless])).ravel()


@pytest.mark.parametrize("which,max_depth", [("cornell", 8), ("materials", 6), ("materials", 2)])
def test_colour_matches_builtin_path(mi, which, max_depth):
    from lbf.datagen.renderer import render_reference

    scene = _cornell(mi, 32) if which == "cornell" else _materials(mi, 32, 32)
    ref = render_reference(scene, 512, seed=7, max_depth=max_depth, pass_spp=128, progress=False)
    p_mean, p_var = _path_mean_var(mi, scene, spp=64, passes=8, max_depth=max_depth)
    z = _block_z(ref.mean.astype(np.float64), ref.var.astype(np.float64), p_mean, p_var, block=8)
    assert z.size >= 24
    # <= 16 blocks x 3 channels: |z| > 4.5 has probability < 3e-4 overall if both estimate the same image.
    assert np.abs(z).max() < 4.5, f"max |z| = {np.abs(z).max():.2f}"
    assert np.mean(z * z) < 2.0, f"mean z^2 = {np.mean(z * z):.2f} (expected ~1)"
    # The test has power: a 5 % brightness error would be caught.
    z_bad = _block_z(1.05 * ref.mean.astype(np.float64), ref.var.astype(np.float64), p_mean, p_var, block=8)
    assert np.abs(z_bad).max() > 4.5


# ------------------------------------------------------------------ feature sanity

@pytest.fixture
def materials_buffers(mi):
    from lbf.datagen.renderer import render_buffers

    scene = _materials(mi, 32, 24)
    return scene, render_buffers(scene, 8, seed=3, max_depth=6, record_samples=True)


def test_buffer_attributes_and_shapes(materials_buffers):
    _, b = materials_buffers
    assert (b.height, b.width, b.spp) == (24, 32, 8)
    assert b.attributes["seed"] == 3 and b.attributes["max_depth"] == 6
    assert b.attributes["renderer"].startswith("mitsuba 3.") and b.attributes["renderer"].endswith("lbf_features")
    assert b.samples.data.shape == (24, 32, 8, len(ch.SAMPLE_CHANNELS))


def test_stats_are_those_of_the_samples(materials_buffers):
    _, b = materials_buffers
    recs = b.samples.data
    for feat in ch.PRIMARY_FEATURES:
        want = stats_from_samples(b.samples.feature(feat).astype(np.float64))
        fs = b[feat]
        np.testing.assert_allclose(fs.mean, want[ch.MEAN], rtol=1e-5, atol=1e-5, err_msg=feat)
        np.testing.assert_allclose(fs.half0, want[ch.HALF0], rtol=1e-5, atol=1e-5, err_msg=feat)
        np.testing.assert_allclose(fs.half1, want[ch.HALF1], rtol=1e-5, atol=1e-5, err_msg=feat)
        np.testing.assert_allclose(fs.var, want[ch.VAR], rtol=1e-3, atol=1e-7, err_msg=feat)
        # Equal sample counts: the two half buffers average to the mean.
        np.testing.assert_allclose((fs.half0 + fs.half1) / 2, fs.mean, rtol=1e-5, atol=1e-5, err_msg=feat)
    assert recs.dtype == np.float32


def test_screen_positions_lie_in_their_pixel(materials_buffers):
    _, b = materials_buffers
    sx, sy = b.samples.channel("screen.X"), b.samples.channel("screen.Y")
    ys, xs = np.mgrid[0:b.height, 0:b.width]
    assert (np.floor(sx) == xs[..., None]).all() and (np.floor(sy) == ys[..., None]).all()
    # Pixel offsets are random, not all at the centre.
    assert 0.2 < (sx - np.floor(sx)).std() < 0.4


def test_normals_albedo_visibility(materials_buffers):
    scene, b = materials_buffers
    s = b.samples
    n = s.feature(ch.NORMAL)
    w = s.feature(ch.WORLD)
    nlen = np.linalg.norm(n, axis=-1)
    hit = nlen > 0.5
    assert 0.2 < hit.mean() < 0.95  # the scene has both hits and escaped rays
    np.testing.assert_allclose(nlen[hit], 1.0, atol=1e-4)
    assert (nlen[~hit] == 0).all()

    # Escaped rays: world = ray origin + d * 2 * bbox diagonal; the origin sits on the near clip plane
    # (0.01 in front of the camera), so the distance from the camera is far + ~0.01.
    bbox = scene.bbox()
    far = 2.0 * float(np.linalg.norm(np.array(bbox.max) - np.array(bbox.min)))
    dist = np.linalg.norm(w - np.array([0.0, 1.2, 4.0]), axis=-1)
    np.testing.assert_allclose(dist[~hit], far + 0.01, atol=0.005)

    t1, t2 = s.feature(ch.TEXTURE1), s.feature(ch.TEXTURE2)
    assert t1.min() >= 0 and t1.max() <= 1 and t2.min() >= 0 and t2.max() <= 1
    assert (t1[~hit] == 0).all()

    vis = s.channel("visibility.V")
    assert set(np.unique(vis)) <= {0.0, 1.0}
    assert (vis[~hit] == 0).all()

    # Diffuse floor (y = 0, normal +y): albedo is exactly its reflectance, and most of it sees the light.
    floor = hit & (np.abs(w[..., 1]) < 1e-4) & (n[..., 1] > 0.999)
    assert floor.sum() > 100
    np.testing.assert_allclose(t1[floor], np.broadcast_to(FLOOR_RGB, t1[floor].shape), atol=1e-6)
    assert vis[floor].mean() > 0.5

    def on_sphere(c):
        return hit & (np.abs(np.linalg.norm(w - np.array(c), axis=-1) - 0.5) < 1e-3)

    glass, gold = on_sphere(SPHERE_GLASS), on_sphere(SPHERE_GOLD)
    assert glass.sum() > 20 and gold.sum() > 20
    # Smooth dielectric: sampled weight * eta^2 is 1 for reflection and refraction alike.
    np.testing.assert_allclose(t1[glass], 1.0, atol=1e-5)
    # Purely specular: no emitter sample, so visibility 0.
    assert (vis[glass] == 0).all()
    # Rough gold: a one-sample estimate, reddish-yellow on average and inside [0, 1].
    g = t1[gold].mean(0)
    assert g[0] > g[2] and 0.2 < g[0] <= 1.0
    # Through or off the glass there is almost always a second hit (its far side, the floor...).
    assert (t2[glass].max(-1) > 0).mean() > 0.5


def test_random_parameters(materials_buffers, mi):
    from lbf.datagen.renderer import render_buffers

    _, b = materials_buffers
    s = b.samples
    # Pinhole camera, static scene: lens is the constant 0.5, time the sensor's shutter-open time.
    assert (s.channel("lens.U") == 0.5).all() and (s.channel("lens.V") == 0.5).all()
    assert (s.channel("time.T") == 0.0).all()
    lu = s.channel("light.U")
    assert lu.min() >= 0 and lu.max() < 1 and 0.25 < lu.std() < 0.33  # uniform on [0, 1): std 0.289

    thin = render_buffers(_materials(mi, 16, 12, thinlens=True), 4, seed=1, max_depth=3, record_samples=True)
    lens = thin.samples.data[..., ch.sample_channel_index("lens.U"):ch.sample_channel_index("lens.V") + 1]
    assert lens.min() >= 0 and lens.max() < 1 and 0.25 < lens.std() < 0.33


def test_seeds_are_deterministic_and_distinct(mi):
    from lbf.datagen.renderer import render_buffers

    scene = _cornell(mi, 16)
    a = render_buffers(scene, 4, seed=5)
    b = render_buffers(scene, 4, seed=5)
    c = render_buffers(scene, 4, seed=6)
    np.testing.assert_array_equal(a.color, b.color)
    assert not np.array_equal(a.color, c.color)
    # The two halves use different random numbers.
    assert not np.array_equal(a[ch.COLOR].half0, a[ch.COLOR].half1)


@pytest.mark.parametrize("limit", [600, 100])  # 16x16 px: split the samples / split the pixels
def test_chunked_passes_give_consistent_stats(mi, monkeypatch, limit):
    import lbf.datagen.renderer as renderer

    scene = _cornell(mi, 16)
    monkeypatch.setattr(renderer, "MAX_SAMPLES_PER_PASS", limit)
    b = renderer.render_buffers(scene, 6, seed=2, record_samples=True)
    for feat in (ch.SCREEN, ch.COLOR, ch.VISIBILITY):
        want = stats_from_samples(b.samples.feature(feat).astype(np.float64))
        np.testing.assert_allclose(b[feat].mean, want[ch.MEAN], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b[feat].var, want[ch.VAR], rtol=1e-3, atol=1e-7)
    ys, xs = np.mgrid[0:16, 0:16]
    assert (np.floor(b.samples.channel("screen.X")) == xs[..., None]).all()
    assert (np.floor(b.samples.channel("screen.Y")) == ys[..., None]).all()
    # Each (pixel-chunk, sample-chunk) pass has its own seed: no repeated samples within a pixel.
    sx = b.samples.channel("screen.X")
    assert all(np.unique(sx[y, x]).size == 6 for y in range(16) for x in range(16))


def test_time_strata(mi):
    from lbf.datagen.renderer import render_buffers, render_reference

    scene = _cornell(mi, 8)
    calls = []
    b = render_buffers(scene, 8, seed=4, record_samples=True, set_time=calls.append, time_strata=3)
    # Each half (4 samples) is split into 3 strata (2+1+1 samples), one pass each, times jittered in stratum k.
    assert len(calls) == 6
    for half in (0, 1):
        ts = calls[3 * half: 3 * half + 3]
        assert all(k / 3 <= t < (k + 1) / 3 for k, t in enumerate(ts))
        rec = b.samples.channel("time.T")[:, :, 4 * half: 4 * half + 4]
        np.testing.assert_allclose(rec, np.broadcast_to([ts[0], ts[0], ts[1], ts[2]], rec.shape), rtol=1e-6)
    assert b.attributes["time_strata"] == 3

    rcalls = []
    ref = render_reference(scene, 20, seed=1, pass_spp=8, set_time=rcalls.append, time_strata=2, progress=False)
    # 10 samples per stratum, each in ceil(10/8) = 2 passes of 5, each pass at its own time in its stratum.
    assert len(rcalls) == 4 and ref.attributes["passes"] == 4 and ref.attributes["time_strata"] == 2
    assert [int(t * 2) for t in rcalls] == [0, 0, 1, 1] and len(set(rcalls)) == 4
    # Fewer instants than strata (one per REF_SPP_PER_INSTANT = 8 spp): the strata shrink and still cover [0, 1).
    rcalls.clear()
    ref = render_reference(scene, 16, seed=1, pass_spp=8, set_time=rcalls.append, time_strata=4, progress=False)
    assert [int(t * 2) for t in rcalls] == [0, 1] and ref.attributes["time_strata"] == 2
    # Without set_time the scene is static: one stratum.
    assert render_buffers(scene, 4, seed=1, time_strata=3).attributes["time_strata"] == 1


def test_motion_time_instants_follow_spp(mi):
    """Issue 12: a motion render's shutter instants grow with its sample count (they were fixed at 4)."""
    from lbf.datagen.renderer import REF_SPP_PER_INSTANT, reference_plan, render_buffers
    from lbf.datagen.scenes import MOTION_TIME_STRATA, make_scene

    assert make_scene("motion", 3, 16, 16).time_strata == MOTION_TIME_STRATA
    scene = _cornell(mi, 8)
    for spp in (4, 16, 32):
        calls = []
        b = render_buffers(scene, spp, seed=spp, set_time=calls.append, time_strata=MOTION_TIME_STRATA)
        # one 1-spp pass per instant: spp/2 jittered strata in each half buffer, each covering [0, 1)
        assert len(calls) == spp and len(set(calls)) == spp and b.attributes["time_strata"] == spp // 2
        for half in (0, 1):
            ts = calls[half * spp // 2: (half + 1) * spp // 2]
            assert sorted(int(t * spp // 2) for t in ts) == list(range(spp // 2))
    assert REF_SPP_PER_INSTANT == 8
    for spp, instants in ((1024, 128), (4096, 512), (100, 13)):
        plan = reference_plan(spp, 7, time_strata=MOTION_TIME_STRATA, timed=True)
        times = [t for _n, t in plan]
        assert len(plan) == instants and len(set(times)) == instants and sum(n for n, _t in plan) == spp
        assert sorted(int(t * instants) for t in times) == list(range(instants))
        assert max(n for n, _t in plan) <= REF_SPP_PER_INSTANT
    # a static scene keeps its 128-spp passes
    assert [n for n, t in reference_plan(1024, 7, time_strata=MOTION_TIME_STRATA)] == [128] * 8


@pytest.mark.slow
def test_motion_references_agree_within_their_variance(mi):
    """Two references of a moving scene with different seeds differ by their noise alone: the mean over
    pixels of (A - B)^2 / (var A + var B) is ~1 (chi-square); with the old 4 shutter instants it was ~2."""
    from lbf.datagen.renderer import render_reference
    from lbf.datagen.scenes import make_scene

    spec = make_scene("motion", 2, 32, 32)  # three moving objects
    scene = spec.load()
    set_time = spec.make_set_time(scene)

    def ratio(strata: int) -> float:
        a, b = (render_reference(scene, 512, seed=s, set_time=set_time, time_strata=strata, max_depth=2,
                                 progress=False) for s in (3, 4))
        v = a.var + b.var
        return float(np.mean(np.where(v > 0, (a.mean - b.mean) ** 2 / np.maximum(v, 1e-30), 0.0)))

    assert 0.8 < ratio(spec.time_strata) < 1.2
    assert ratio(4) > 1.5  # the control: the test fails on the old time sampling


def test_reference_passes_and_variance(mi):
    from lbf.datagen.renderer import render_buffers, render_reference

    scene = _cornell(mi, 16)
    ref = render_reference(scene, 96, seed=2, pass_spp=32, progress=False)
    assert ref.spp == 96 and ref.attributes["passes"] == 3 and ref.attributes["seed"] == 2
    assert ref.mean.dtype == np.float32 and ref.var.dtype == np.float32
    assert (ref.var >= 0).all() and ref.var.mean() > 0
    # Variance of the mean scales like 1/spp: 96 spp against 8 spp noisy buffers, ratio ~12.
    noisy = render_buffers(scene, 8, seed=9)
    ratio = noisy[ch.COLOR].var.mean() / ref.var.mean()
    assert 6 < ratio < 24


def test_bad_arguments(mi):
    from lbf.datagen.renderer import render_buffers, render_reference

    scene = _cornell(mi, 8)
    with pytest.raises(BufferError, match="even"):
        render_buffers(scene, 3, seed=0)
    with pytest.raises(ValueError, match="time_strata"):
        render_buffers(scene, 4, seed=0, time_strata=0)
    with pytest.raises(ValueError, match="max_depth"):
        render_buffers(scene, 4, seed=0, max_depth=0)
    with pytest.raises(ValueError, match="spp"):
        render_reference(scene, 0, seed=0)
    with pytest.raises(ValueError, match="no sensor"):
        render_buffers(mi.load_dict({"type": "scene", "s": {"type": "sphere"}}), 4, seed=0)


def test_integrator_works_through_mi_render(mi):
    """Registered as a normal plugin: mi.render gives colour plus the AOV channels."""
    from lbf.datagen.integrator import AOV_NAMES

    scene = _cornell(mi, 8)
    img = np.array(mi.render(scene, integrator=mi.load_dict({"type": "lbf_features"}), spp=4))
    assert img.shape == (8, 8, 3 + len(AOV_NAMES))
    assert np.isfinite(img).all() and img[..., :3].mean() > 0


@pytest.mark.slow
@pytest.mark.parametrize("family", ["dof", "soft_shadows", "glossy", "glass", "textured", "envmap", "indirect",
                                    "motion", "thin", "many_lights", "hifreq", "mixed", "hard_lights", "window_room"])
def test_colour_matches_builtin_path_on_scene_families(mi, family):
    """Same block z-test on every procedural family (motion: the scene at its load-time pose)."""
    from lbf.datagen.renderer import render_reference
    from lbf.datagen.scenes import make_scene

    scene = mi.load_dict(make_scene(family, 11, 32, 32).scene_dict)
    ref = render_reference(scene, 512, seed=3, max_depth=8, pass_spp=128, progress=False)
    p_mean, p_var = _path_mean_var(mi, scene, spp=64, passes=8, max_depth=8)
    z = _block_z(ref.mean.astype(np.float64), ref.var.astype(np.float64), p_mean, p_var, block=8)
    assert z.size >= 24
    assert np.abs(z).max() < 4.5, f"max |z| = {np.abs(z).max():.2f}"
    assert np.mean(z * z) < 2.0, f"mean z^2 = {np.mean(z * z):.2f}"


def test_scene_samplers(mi):
    """Samplers that accept any sample count are used; square-count ones fall back to independent."""
    import warnings

    from lbf.datagen.renderer import render_buffers

    for kind, falls_back in (("independent", False), ("multijitter", False), ("stratified", True)):
        d = mi.cornell_box()
        d["sensor"]["film"].update(width=8, height=8, rfilter={"type": "box"})
        d["sensor"]["sampler"] = {"type": kind}
        scene = mi.load_dict(d)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            b = render_buffers(scene, 6, seed=1)
        assert any("independent sampler" in str(w.message) for w in caught) == falls_back, kind
        assert b.color.mean() > 0


@pytest.mark.parametrize("pdf_a, pdf_b, want", [
    (1.0, 1.0, 0.5), (3.0, 4.0, 9.0 / 25.0), (0.0, 0.0, 0.0), (0.0, 2.0, 0.0),
    (float("inf"), 1.0, 1.0),   # delta / infinite density: no other strategy finds the sample
    (1.0, float("inf"), 0.0),
])
def test_mis_weight(mi, pdf_a, pdf_b, want):
    from lbf.datagen.integrator import _mis_weight

    got = _mis_weight(mi.Float(pdf_a), mi.Float(pdf_b))
    assert float(np.asarray(got).reshape(-1)[0]) == pytest.approx(want, abs=1e-7)
