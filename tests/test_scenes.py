"""Procedural scene families: determinism, JSON-able params, every family loads and renders at 16 px."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lbf.datagen import scenes
from lbf.datagen.scenes import FAMILIES, SceneError, make_scene


def test_at_least_eight_families():
    assert len(FAMILIES) >= 8
    assert len(set(FAMILIES)) == len(FAMILIES)


@pytest.mark.parametrize("family", FAMILIES)
def test_params_deterministic_and_jsonable(family, mitsuba_variant):
    a = make_scene(family, 7, 16, 16)
    b = make_scene(family, 7, 16, 16)
    c = make_scene(family, 8, 16, 16)
    text = json.dumps(a.params, sort_keys=True)  # raises if not JSON-able
    assert text == json.dumps(b.params, sort_keys=True)
    assert text != json.dumps(c.params, sort_keys=True)
    assert a.params["family"] == family and a.params["seed"] == 7
    # the resolution sets only the film: the drawn scene is the same
    d = make_scene(family, 7, 32, 24)
    strip = lambda p: {k: v for k, v in p.items() if k not in ("width", "height")}  # noqa: E731
    assert strip(d.params) == strip(a.params)


@pytest.mark.parametrize("family", FAMILIES)
def test_family_loads_and_renders(family, mitsuba_variant):
    import mitsuba as mi

    spec = make_scene(family, 3, 16, 12)
    film = spec.scene_dict["sensor"]["film"]
    assert film["type"] == "hdrfilm" and film["rfilter"] == {"type": "box"}
    assert (film["width"], film["height"]) == (16, 12)
    scene = mi.load_dict(spec.scene_dict)
    img = np.array(mi.render(scene, spp=8, seed=1))
    assert img.shape == (12, 16, 3)
    assert np.isfinite(img).all()
    assert img.mean() > 1e-3, f"{family} renders black"
    if family == "dof":
        assert spec.scene_dict["sensor"]["type"] == "thinlens"
        assert spec.scene_dict["sensor"]["aperture_radius"] > 0
    if family == "motion":
        assert spec.time_strata > 1
    else:
        assert spec.time_strata == 1 and spec.make_set_time(scene) is None


def test_motion_set_time_moves_objects(mitsuba_variant):
    import mitsuba as mi

    spec = make_scene("motion", 5, 16, 16)
    scene = mi.load_dict(spec.scene_dict)
    set_time = spec.make_set_time(scene)
    assert set_time is not None
    moving = spec.motion[0]
    vel = np.asarray(moving["velocity"])

    def bbox_centre() -> np.ndarray:
        shape = next(s for s in scene.shapes() if s.id() == moving["key"])
        bb = shape.bbox()
        return (np.array(bb.min) + np.array(bb.max)) / 2

    set_time(0.0)
    c0 = bbox_centre()
    set_time(0.75)
    c1 = bbox_centre()
    # centred motion: t=0 is the base pose minus vel/2, t=0.75 plus vel/4
    assert np.allclose(c1 - c0, 0.75 * vel, atol=1e-3)
    set_time(0.5)
    assert np.allclose(bbox_centre(), np.asarray(moving["center"]), atol=1e-3)
    with pytest.raises(ValueError):
        set_time(1.5)


def test_unknown_family_and_bad_size():
    with pytest.raises(SceneError, match="unknown scene family"):
        make_scene("nope", 0, 16, 16)
    with pytest.raises(SceneError, match="positive"):
        make_scene("dof", 0, 0, 16)


def test_procedural_textures_range(rng):
    for kind in scenes.TEXTURE_KINDS:
        tex = scenes.procedural_texture(rng, kind, 32)
        assert tex.shape == (32, 32, 3) and tex.dtype == np.float32
        assert tex.min() >= 0.02 - 1e-7 and tex.max() <= 0.9 + 1e-7
        assert tex.std() > 0.01, f"{kind} texture is flat"
    noise = scenes.value_noise(rng, 32)
    assert noise.min() == pytest.approx(0.0) and noise.max() == pytest.approx(1.0)


def test_sky_envmap_layout(rng):
    img, params = scenes.sky_envmap(rng, 16)
    assert img.shape == (16, 32, 3) and img.dtype == np.float32
    assert np.isfinite(img).all() and img.min() >= 0
    # the sun is the brightest spot, in the upper hemisphere (row 0 is up)
    row = np.unravel_index(np.argmax(img.sum(-1)), img.shape[:2])[0]
    assert row < 8
    assert img.max() > 10 * np.median(img)
    assert params["sun_strength"] > 0


# ----------------------------------------------------------------- the families added for issue 12

NEW_FAMILIES = ("thin", "many_lights", "hifreq", "mixed", "hard_lights", "window_room")


def test_train_and_heldout_families_partition_the_families():
    assert set(NEW_FAMILIES) <= set(FAMILIES)
    assert set(scenes.TRAIN_FAMILIES) | set(scenes.HELDOUT_FAMILIES) == set(FAMILIES)
    assert not set(scenes.TRAIN_FAMILIES) & set(scenes.HELDOUT_FAMILIES)
    assert scenes.HELDOUT_FAMILIES and len(scenes.TRAIN_FAMILIES) >= 8
    from lbf.datagen.datagen import DatagenConfig

    assert DatagenConfig().families == scenes.TRAIN_FAMILIES


def _bsdf_types(scene_dict) -> list[str]:
    out = []
    for v in scene_dict.values():
        if isinstance(v, dict) and "bsdf" in v:
            out.append(v["bsdf"]["type"])
    return out


def _emitters(scene_dict) -> list[str]:
    out = []
    for v in scene_dict.values():
        if isinstance(v, dict):
            if "emitter" in v:
                out.append("area")
            elif v.get("type") in ("directional", "spot", "point", "envmap", "constant"):
                out.append(v["type"])
    return out


def _check_structure(family: str, spec) -> None:
    """What each new family promises, read off the drawn scene (so a family that lost its effect fails)."""
    d, p = spec.scene_dict, spec.params
    if family == "thin":
        assert p["lattice"]["half_thickness"] <= 0.03 and len(p["lattice"]["x"]) >= 4
        assert p["wires"]["wires"] and max(w["radius"] for w in p["wires"]["wires"]) <= 0.025
    elif family == "many_lights":
        assert _emitters(d).count("area") >= 8
        assert all(lp["radius"] <= 0.12 for lp in p["lights"])
    elif family == "hifreq":
        scales = [p["floor"]["material"]["uv_scale"], p["backdrop"]["material"]["uv_scale"]]
        scales += [o["material"]["uv_scale"] for o in p["objects"]]
        assert min(scales) >= 6 and max(scales) >= 12
    elif family == "mixed":
        kinds = set(_bsdf_types(d))
        assert "roughconductor" in kinds and "diffuse" in kinds
        assert kinds & {"dielectric", "roughdielectric"}
    elif family == "hard_lights":
        em = _emitters(d)
        assert "directional" in em and "area" not in em and "envmap" not in em[:1]
    elif family == "window_room":
        assert "envmap" in _emitters(d) and "area" not in _emitters(d)
        assert {f"wall_left_{n}" for n in ("below", "above", "side0", "side1")} <= set(d)


@pytest.mark.parametrize("family", NEW_FAMILIES)
def test_new_family_renders_finite_features_at_32px(family, mitsuba_variant):
    """Each new family through the lbf renderer at 32 px and 4 spp: finite features, not black, its effect drawn."""
    from lbf import channels as ch
    from lbf.datagen.renderer import render_buffers

    for seed in (0, 1):
        spec = make_scene(family, seed, 32, 32)
        _check_structure(family, spec)
    buf = render_buffers(spec.load(), 4, seed=1, max_depth=8)
    assert (buf.height, buf.width, buf.spp) == (32, 32, 4)
    for feat in ch.PRIMARY_FEATURES:
        for stat in ch.STATS:
            assert np.isfinite(buf[feat].stat(stat)).all(), f"{family}: {feat}.{stat} not finite"
    assert buf.color.mean() > 1e-3, f"{family} renders black"
    # geometry in view: normals are set where primary rays hit something
    normals = np.linalg.norm(buf[ch.NORMAL].stat(ch.MEAN), axis=-1)
    assert (normals > 0.5).mean() > 0.5, f"{family}: little geometry in view"
