"""Procedural scene families for training and test data, built in memory (no files).

Every family is a function of a seed: ``make_scene(family, seed, width, height)``
returns a :class:`SceneSpec` whose ``scene_dict`` is passed to ``mi.load_dict``
and whose ``params`` (JSON-able) record what was drawn. Each family stresses
one effect and mixes in others at random (materials, colours, camera pose,
textured floors, a touch of depth of field or environment light):

- ``dof``: thin-lens camera, objects spread in depth, focus on one of them;
- ``soft_shadows``: a large area light and occluders (posts, boxes, a slatted roof);
- ``glossy``: rough conductors (Au, Cu, Al, ...) and rough plastics;
- ``glass``: dielectric / rough dielectric objects, caustics from a small light;
- ``textured``: numpy-generated bitmap textures and checkerboards at varied scales;
- ``envmap``: lighting from a procedural float32 lat-long sky (sun, clouds, ground);
- ``indirect``: a closed room lit by a light hidden behind a partition (bounces only);
- ``motion``: moving objects; rendered in passes, each at one shutter time set
  through ``make_set_time(scene)`` (mi.traverse parameters), as many instants as
  1-spp passes (noisy) or 8-spp passes (references);
- ``thin``: a lattice of bars and loose wires a pixel wide or less;
- ``many_lights``: 8-40 small coloured spherical lights;
- ``hifreq``: checkerboards and bitmaps at high uv scales on every surface, grazing views;
- ``mixed``: rough conductor, dielectric and diffuse objects in the same scene;
- ``hard_lights``: delta lights only (a directional sun, spot lights) plus a fill;
- ``window_room``: a closed room lit by a sky through one window.

Participating media are not among them: the lbf_features integrator traces surfaces only.
``HELDOUT_FAMILIES`` are kept out of training sets (``TRAIN_FAMILIES``).

The film is always an ``hdrfilm`` with a ``box`` reconstruction filter (pixel
noise must be independent). The sensor's sampler is ``independent`` and the
integrator a built-in ``path`` (max_depth 8) so that ``mi.render`` works; the
lbf renderer uses its own integrator and sample counts.

Mitsuba is imported inside functions only: ``import lbf.datagen.scenes`` is cheap.
"""
from __future__ import annotations

from lbf.errors import LbfError

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

FAMILIES: tuple[str, ...] = ("dof", "soft_shadows", "glossy", "glass", "textured", "envmap", "indirect", "motion",
                              "thin", "many_lights", "hifreq", "mixed", "hard_lights", "window_room")
#: Families never rendered into training data: a held-out set draws on them (and on other dataset seeds) to test
#: generalisation to effects the network has not seen (docs/datagen.md, "Training and held-out split").
HELDOUT_FAMILIES: tuple[str, ...] = ("mixed", "hard_lights")
#: The families of a training set (``lbf datagen``'s default): every family but HELDOUT_FAMILIES, in FAMILIES order.
TRAIN_FAMILIES: tuple[str, ...] = tuple(f for f in FAMILIES if f not in HELDOUT_FAMILIES)

#: Time strata (shutter instants) of the motion family: a cap no render reaches, so the instants follow the
#: sample count (issue 12: with 4, every render, references included, integrated the shutter at 4 instants
#: and two 2048-spp references disagreed by 7x their variance). A noisy render at spp N traces N passes of
#: 1 spp, each at its own jittered instant; a reference one instant per renderer.REF_SPP_PER_INSTANT spp.
MOTION_TIME_STRATA = 1 << 16

_CONDUCTORS = ("Au", "Cu", "Al", "Ag", "Cr", "Ir", "Rh", "W")


class SceneError(LbfError, ValueError):
    """Unknown family or bad scene arguments."""


@dataclass
class SceneSpec:
    """A procedural scene: the ``mi.load_dict`` dictionary plus what was drawn.

    ``params`` is JSON-able (floats, ints, strings, lists, dicts).
    ``time_strata`` > 1 only for scenes with motion; then ``make_set_time(scene)``
    returns ``set_time(t)`` that moves the loaded scene to shutter time t in [0, 1).
    """

    family: str
    seed: int
    width: int
    height: int
    scene_dict: dict[str, Any]
    params: dict[str, Any]
    time_strata: int = 1
    motion: list[dict[str, Any]] = field(default_factory=list)

    def load(self) -> Any:
        """The ``mi.Scene`` of ``scene_dict``, its shapes and emitters in the dictionary's order.

        Mitsuba's default object merging (``optimize=True``) orders them by Python
        hashes, so the same seed rendered differently under another PYTHONHASHSEED
        (the emitter order decides which light a light sample picks). We merge nothing.
        """
        return _mi().load_dict(self.scene_dict, optimize=False)

    def make_set_time(self, scene: Any) -> Callable[[float], None] | None:
        """``set_time(t)`` for a scene loaded from ``scene_dict``, or None for a static scene."""
        if not self.motion:
            return None
        return _make_set_time(scene, self.motion)


# ----------------------------------------------------------------- helpers

def _f(v: Any) -> Any:
    """Plain Python floats (Mitsuba rejects numpy scalars); lists stay lists."""
    if isinstance(v, (list, tuple, np.ndarray)):
        return [float(x) for x in np.asarray(v, dtype=np.float64).ravel()]
    return float(v)


def _mi():
    from lbf.datagen.mitsuba_setup import init_mitsuba

    init_mitsuba()
    import mitsuba as mi

    return mi


def _transform(translate=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0), rotate_y: float = 0.0, rotate_x: float = 0.0):
    mi = _mi()
    t = mi.ScalarTransform4f().translate(_f(translate))
    if rotate_y:
        t = t.rotate([0.0, 1.0, 0.0], float(rotate_y))
    if rotate_x:
        t = t.rotate([1.0, 0.0, 0.0], float(rotate_x))
    return t.scale(_f(scale))


def _look_at(origin, target, up=(0.0, 1.0, 0.0)):
    return _mi().ScalarTransform4f().look_at(origin=_f(origin), target=_f(target), up=_f(up))


def _rgb(value) -> dict[str, Any]:
    return {"type": "rgb", "value": _f(value)}


def _random_colour(rng: np.random.Generator, lo: float = 0.1, hi: float = 0.85) -> list[float]:
    """A saturated-ish random albedo in [lo, hi] (hue, then mix with grey)."""
    h = rng.random()
    base = np.array([abs(h * 6 - 3) - 1, 2 - abs(h * 6 - 2), 2 - abs(h * 6 - 4)]).clip(0, 1)
    sat = rng.uniform(0.2, 0.9)
    c = (1 - sat) + sat * base
    return list(lo + (hi - lo) * c * rng.uniform(0.6, 1.0))


# ----------------------------------------------------------------- textures

def value_noise(rng: np.random.Generator, size: int, octaves: int = 4, base: int = 4) -> np.ndarray:
    """Tileable-ish fractal value noise, (size, size) float32 in [0, 1]."""
    out = np.zeros((size, size), np.float64)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = base * 2 ** o
        grid = rng.random((n + 1, n + 1))
        grid[-1, :], grid[:, -1] = grid[0, :], grid[:, 0]
        u = np.linspace(0, n, size, endpoint=False)
        i = u.astype(int)
        fr = u - i
        fr = fr * fr * (3 - 2 * fr)  # smoothstep interpolation
        a = grid[i][:, i] * (1 - fr)[None, :] + grid[i][:, i + 1] * fr[None, :]
        b = grid[i + 1][:, i] * (1 - fr)[None, :] + grid[i + 1][:, i + 1] * fr[None, :]
        out += amp * (a * (1 - fr)[:, None] + b * fr[:, None])
        total += amp
        amp *= 0.5
    out /= total
    out = (out - out.min()) / max(out.max() - out.min(), 1e-6)
    return out.astype(np.float32)


def procedural_texture(rng: np.random.Generator, kind: str, size: int = 128) -> np.ndarray:
    """A colour texture (size, size, 3) float32 in [0.02, 0.9]: noise, marble, stripes, dots or bricks."""
    c0, c1 = np.array(_random_colour(rng)), np.array(_random_colour(rng))
    y, x = np.mgrid[0:size, 0:size].astype(np.float64) / size
    if kind == "noise":
        m = value_noise(rng, size, octaves=5, base=int(rng.integers(2, 6)))
    elif kind == "marble":
        turb = value_noise(rng, size, octaves=5, base=4)
        freq = int(rng.integers(2, 7))
        m = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * x + 2.5 * turb))
    elif kind == "stripes":
        freq = int(rng.integers(3, 16))
        ang = rng.uniform(0, np.pi)
        m = (np.sin(2 * np.pi * freq * (np.cos(ang) * x + np.sin(ang) * y)) > 0).astype(np.float64)
    elif kind == "dots":
        n = int(rng.integers(3, 10))
        fx, fy = (x * n) % 1 - 0.5, (y * n) % 1 - 0.5
        m = (fx ** 2 + fy ** 2 < rng.uniform(0.04, 0.16)).astype(np.float64)
    elif kind == "bricks":
        rows = int(rng.integers(4, 12))
        ry = y * rows
        offs = (np.floor(ry) % 2) * 0.5
        rx = x * rows / 2 + offs
        mortar = (ry % 1 < 0.1) | (rx % 1 < 0.05)
        jitter = value_noise(rng, size, octaves=3, base=8)
        m = np.where(mortar, 0.0, 0.7 + 0.3 * jitter)
        c0 = np.array([0.7, 0.7, 0.68]) * rng.uniform(0.5, 1.0)  # mortar is greyish
    else:
        raise SceneError(f"unknown texture kind {kind!r}")
    img = c0[None, None] * (1 - m[..., None]) + c1[None, None] * m[..., None]
    return np.ascontiguousarray(np.clip(img, 0.02, 0.9), dtype=np.float32)


TEXTURE_KINDS: tuple[str, ...] = ("noise", "marble", "stripes", "dots", "bricks")


def _bitmap_texture(rng: np.random.Generator, kind: str | None = None, uv_scale: float | None = None
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    mi = _mi()
    kind = kind or str(rng.choice(TEXTURE_KINDS))
    uv_scale = float(uv_scale if uv_scale is not None else rng.choice([1.0, 2.0, 3.0, 5.0, 8.0]))
    tex = {"type": "bitmap", "bitmap": mi.Bitmap(procedural_texture(rng, kind, 128)), "raw": True,
           "filter_type": "bilinear", "to_uv": mi.ScalarTransform4f().scale([uv_scale, uv_scale, 1.0])}
    return tex, {"texture": kind, "uv_scale": uv_scale}


def _checker_texture(rng: np.random.Generator, uv_scale: float | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    mi = _mi()
    uv_scale = float(uv_scale if uv_scale is not None else rng.choice([2.0, 4.0, 8.0, 16.0, 32.0]))
    c0, c1 = _random_colour(rng, 0.05, 0.4), _random_colour(rng, 0.4, 0.9)
    tex = {"type": "checkerboard", "color0": _rgb(c0), "color1": _rgb(c1),
           "to_uv": mi.ScalarTransform4f().scale([uv_scale, uv_scale, 1.0])}
    return tex, {"texture": "checkerboard", "uv_scale": uv_scale}


def sky_envmap(rng: np.random.Generator, height: int = 64) -> tuple[np.ndarray, dict[str, Any]]:
    """A lat-long sky (height, 2*height, 3) float32, row 0 up: gradient, clouds, ground and a sun."""
    w = 2 * height
    theta = (np.arange(height) + 0.5) / height * np.pi          # 0 = zenith
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    elev = np.pi / 2 - th
    zenith = np.array([0.15, 0.3, 0.8]) * rng.uniform(0.5, 1.5)
    horizon = np.array([0.9, 0.85, 0.8]) * rng.uniform(0.6, 1.4)
    ground = np.array(_random_colour(rng, 0.05, 0.35))
    t = np.clip(elev / (np.pi / 2), 0, 1)[..., None] ** 0.5
    sky = horizon * (1 - t) + zenith * t
    clouds = value_noise(rng, w, octaves=4, base=4)[:height] * rng.uniform(0.0, 1.2)
    sky = sky * (1 - 0.6 * clouds[..., None]) + 0.9 * clouds[..., None] * horizon
    img = np.where((elev > 0)[..., None], sky, ground[None, None] * np.ones_like(sky))
    sun_el, sun_az = rng.uniform(0.15, 1.2), rng.uniform(0, 2 * np.pi)
    sun_size = rng.uniform(0.03, 0.12)
    d = np.array([np.cos(sun_el) * np.cos(sun_az), np.sin(sun_el), np.cos(sun_el) * np.sin(sun_az)])
    dirs = np.stack([np.cos(elev) * np.cos(ph), np.sin(elev), np.cos(elev) * np.sin(ph)], -1)
    ang = np.arccos(np.clip(dirs @ d, -1, 1))
    sun_strength = rng.uniform(20, 200)
    img = img + sun_strength * np.exp(-0.5 * (ang / sun_size) ** 2)[..., None] * np.array([1.0, 0.95, 0.85])
    params = {"sun_elevation": float(sun_el), "sun_azimuth": float(sun_az), "sun_size": float(sun_size),
              "sun_strength": float(sun_strength)}
    return np.ascontiguousarray(img, dtype=np.float32), params


def _envmap_emitter(rng: np.random.Generator, scale: float = 1.0) -> tuple[dict[str, Any], dict[str, Any]]:
    mi = _mi()
    img, params = sky_envmap(rng, 64)
    params["scale"] = float(scale)
    return {"type": "envmap", "bitmap": mi.Bitmap(img), "scale": float(scale)}, params


# ----------------------------------------------------------------- materials

def _material(rng: np.random.Generator, kind: str | None = None,
              weights: dict[str, float] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """A random BSDF dict and its JSON description."""
    weights = weights or {"diffuse": 0.35, "roughplastic": 0.2, "plastic": 0.05, "roughconductor": 0.15,
                          "conductor": 0.03, "textured": 0.15, "principled": 0.07}
    if kind is None:
        names = list(weights)
        p = np.array([weights[n] for n in names], np.float64)
        kind = str(rng.choice(names, p=p / p.sum()))
    if kind == "diffuse":
        c = _random_colour(rng)
        return {"type": "diffuse", "reflectance": _rgb(c)}, {"bsdf": "diffuse", "colour": c}
    if kind == "textured":
        tex, tp = _bitmap_texture(rng) if rng.random() < 0.6 else _checker_texture(rng)
        return {"type": "diffuse", "reflectance": tex}, {"bsdf": "diffuse", **tp}
    if kind in ("roughplastic", "plastic"):
        c = _random_colour(rng)
        d: dict[str, Any] = {"type": kind, "diffuse_reflectance": _rgb(c)}
        p: dict[str, Any] = {"bsdf": kind, "colour": c}
        if kind == "roughplastic":
            d["alpha"] = p["alpha"] = float(rng.uniform(0.05, 0.4))
        return d, p
    if kind in ("roughconductor", "conductor"):
        m = str(rng.choice(_CONDUCTORS))
        d = {"type": kind, "material": m}
        p = {"bsdf": kind, "material": m}
        if kind == "roughconductor":
            d["alpha"] = p["alpha"] = float(rng.uniform(0.02, 0.45))
            d["distribution"] = p["distribution"] = str(rng.choice(["beckmann", "ggx"]))
        return d, p
    if kind == "principled":
        c = _random_colour(rng)
        metallic, rough = float(rng.uniform(0, 1)), float(rng.uniform(0.1, 0.8))
        return ({"type": "principled", "base_color": _rgb(c), "metallic": metallic, "roughness": rough},
                {"bsdf": "principled", "colour": c, "metallic": metallic, "roughness": rough})
    if kind in ("dielectric", "roughdielectric"):
        eta = float(rng.uniform(1.33, 1.7))
        d = {"type": kind, "int_ior": eta, "ext_ior": 1.0}
        p = {"bsdf": kind, "ior": eta}
        if kind == "roughdielectric":
            d["alpha"] = p["alpha"] = float(rng.uniform(0.03, 0.25))
        return d, p
    raise SceneError(f"unknown material kind {kind!r}")


# ----------------------------------------------------------------- objects

def _place(rng: np.random.Generator, n: int, extent: float, min_dist: float,
           placed: list[np.ndarray] | None = None) -> list[np.ndarray]:
    """n points (x, z) in [-extent, extent]^2, at least min_dist apart (best effort)."""
    pts = list(placed or [])
    out = []
    for _ in range(n):
        best = None
        for _try in range(60):
            p = rng.uniform(-extent, extent, 2)
            if all(np.linalg.norm(p - q) >= min_dist for q in pts):
                best = p
                break
        if best is None:
            best = rng.uniform(-extent, extent, 2)
        pts.append(best)
        out.append(best)
    return out


def _object(rng: np.random.Generator, xz: np.ndarray, bsdf: dict[str, Any], bsdf_params: dict[str, Any],
            shape: str | None = None, size: float | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """A shape resting on the floor (y = 0) at (x, z)."""
    shape = shape or str(rng.choice(["sphere", "sphere", "cube", "cylinder"]))
    s = float(size if size is not None else rng.uniform(0.3, 0.75))
    x, z = float(xz[0]), float(xz[1])
    rot = float(rng.uniform(0, 360))
    if shape == "sphere":
        d = {"type": "sphere", "center": [x, s, z], "radius": s, "bsdf": bsdf}
        p = {"shape": "sphere", "center": [x, s, z], "radius": s}
    elif shape == "cube":
        h = s * float(rng.uniform(0.6, 1.6))
        d = {"type": "cube", "to_world": _transform([x, h, z], [s, h, s], rotate_y=rot), "bsdf": bsdf}
        p = {"shape": "cube", "center": [x, h, z], "half_size": [s, h, s], "rotate_y": rot}
    elif shape == "cylinder":
        h = s * float(rng.uniform(1.0, 3.0))
        d = {"type": "cylinder", "p0": [x, 0.0, z], "p1": [x, h, z], "radius": s * 0.7, "bsdf": bsdf}
        p = {"shape": "cylinder", "p0": [x, 0.0, z], "p1": [x, h, z], "radius": s * 0.7}
        # cap the top so the cylinder reads as a solid
        d = {"body": d, "cap": {"type": "disk", "to_world": _transform([x, h, z], [s * 0.7] * 3, rotate_x=-90),
                                "bsdf": bsdf}}
    else:
        raise SceneError(f"unknown shape {shape!r}")
    p["material"] = bsdf_params
    return d, p


def _add_objects(scene: dict[str, Any], objs: list[tuple[dict[str, Any], dict[str, Any]]], prefix: str = "obj"
                 ) -> list[dict[str, Any]]:
    params = []
    for i, (d, p) in enumerate(objs):
        if "body" in d:  # composite (cylinder + cap)
            scene[f"{prefix}{i}"] = d["body"]
            scene[f"{prefix}{i}_cap"] = d["cap"]
        else:
            scene[f"{prefix}{i}"] = d
        params.append(p)
    return params


def _floor(rng: np.random.Generator, size: float = 12.0, textured_prob: float = 0.5
           ) -> tuple[dict[str, Any], dict[str, Any]]:
    if rng.random() < textured_prob:
        tex, tp = _checker_texture(rng, float(rng.choice([4.0, 8.0, 16.0, 24.0]))) if rng.random() < 0.5 \
            else _bitmap_texture(rng, uv_scale=float(rng.choice([2.0, 4.0, 6.0])))
        bsdf = {"type": "diffuse", "reflectance": tex}
        if rng.random() < 0.3:
            bsdf = {"type": "roughplastic", "diffuse_reflectance": tex, "alpha": float(rng.uniform(0.1, 0.3))}
        bp = {"bsdf": bsdf["type"], **tp}
    else:
        bsdf, bp = _material(rng, weights={"diffuse": 0.7, "roughplastic": 0.3})
    d = {"type": "rectangle", "to_world": _transform([0, 0, 0], [size, size, 1.0], rotate_x=-90), "bsdf": bsdf}
    return d, {"size": size, "material": bp}


def _backdrop(rng: np.random.Generator, z: float = -4.0) -> tuple[dict[str, Any], dict[str, Any]]:
    bsdf, bp = _material(rng, weights={"diffuse": 0.6, "textured": 0.4})
    d = {"type": "rectangle", "to_world": _transform([0, 6.0, z], [12.0, 6.0, 1.0]), "bsdf": bsdf}
    return d, {"z": z, "material": bp}


def _area_light(rng: np.random.Generator, position, target, size: tuple[float, float], power: float = 1.0,
                colour_jitter: float = 0.2) -> tuple[dict[str, Any], dict[str, Any]]:
    """A one-sided rectangular area light at ``position`` facing ``target``.

    Radiance is set so the irradiance at the target is about ``power * pi``
    (a diffuse albedo a then shows radiance ~ a * power).
    """
    position, target = np.asarray(position, float), np.asarray(target, float)
    dist2 = float(np.sum((target - position) ** 2))
    area = 4.0 * size[0] * size[1]
    tint = 1.0 + colour_jitter * rng.uniform(-1, 1, 3)
    radiance = (power * np.pi * dist2 / area) * tint
    d = {"type": "rectangle",
         "to_world": _look_at(position, target, _up_for(target - position)) @ _transform(scale=[size[0], size[1], 1]),
         "emitter": {"type": "area", "radiance": _rgb(radiance)}}
    return d, {"position": _f(position), "target": _f(target), "size": _f(size), "radiance": _f(radiance)}


def _up_for(direction) -> list[float]:
    d = np.asarray(direction, float)
    d = d / (np.linalg.norm(d) + 1e-12)
    return [0.0, 0.0, 1.0] if abs(d[1]) > 0.95 else [0.0, 1.0, 0.0]


def _sphere_light(rng: np.random.Generator, position, radius: float, target, power: float = 1.0
                  ) -> tuple[dict[str, Any], dict[str, Any]]:
    position, target = np.asarray(position, float), np.asarray(target, float)
    dist2 = float(np.sum((target - position) ** 2))
    # a sphere of radiance L seen from distance r gives irradiance L * pi * (R/r)^2
    tint = 1.0 + 0.15 * rng.uniform(-1, 1, 3)
    radiance = power * dist2 / radius ** 2 * tint
    d = {"type": "sphere", "center": _f(position), "radius": float(radius),
         "emitter": {"type": "area", "radiance": _rgb(radiance)}}
    return d, {"position": _f(position), "radius": float(radius), "radiance": _f(radiance)}


def _camera(rng: np.random.Generator, width: int, height: int, target, distance: tuple[float, float],
            elevation_deg: tuple[float, float], fov: tuple[float, float] = (30.0, 45.0),
            azimuth_deg: tuple[float, float] = (-40.0, 40.0), thinlens: dict[str, float] | None = None
            ) -> tuple[dict[str, Any], dict[str, Any]]:
    target = np.asarray(target, float)
    dist = rng.uniform(*distance)
    el, az = np.radians(rng.uniform(*elevation_deg)), np.radians(rng.uniform(*azimuth_deg))
    origin = target + dist * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    f = float(rng.uniform(*fov))
    d = _sensor(width, height, origin, target, f, thinlens)
    p = {"origin": _f(origin), "target": _f(target), "fov": f}
    if thinlens:
        p.update(thinlens)
    return d, p


def _sensor(width: int, height: int, origin, target, fov: float, thinlens: dict[str, float] | None = None
            ) -> dict[str, Any]:
    d: dict[str, Any] = {
        "type": "thinlens" if thinlens else "perspective",
        "fov": float(fov), "fov_axis": "smaller",
        "to_world": _look_at(origin, target),
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "pixel_format": "rgb",
                 "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": 4},
    }
    if thinlens:
        d["aperture_radius"] = float(thinlens["aperture_radius"])
        d["focus_distance"] = float(thinlens["focus_distance"])
    return d


def _base(integrator_depth: int = 8) -> dict[str, Any]:
    return {"type": "scene", "integrator": {"type": "path", "max_depth": integrator_depth}}


def _floored(rng: np.random.Generator, textured_prob: float, backdrop_prob: float = 0.0,
             backdrop_z: float = -3.5) -> tuple[dict[str, Any], dict[str, Any]]:
    """A new (scene, params) pair with a floor and, with probability ``backdrop_prob``, a backdrop at ``backdrop_z``.

    A probability of 1 (always) or 0 (never) draws no random number for the choice, so every family keeps the
    random stream it was written with.
    """
    scene, params = _base(), {}
    scene["floor"], params["floor"] = _floor(rng, textured_prob=textured_prob)
    if backdrop_prob > 0.0 and (backdrop_prob >= 1.0 or rng.random() < backdrop_prob):
        scene["backdrop"], params["backdrop"] = _backdrop(rng, z=backdrop_z)
    return scene, params


def _square_area_light(rng: np.random.Generator, low, high, target, size: tuple[float, float],
                       power: tuple[float, float]) -> tuple[dict[str, Any], dict[str, Any]]:
    """_area_light at a position drawn uniformly in the box [low, high] (x, y, z drawn in that order), facing
    ``target``, square with a half side drawn from ``size``, power drawn from ``power``."""
    pos = np.array([rng.uniform(lo, hi) for lo, hi in zip(low, high)])
    return _area_light(rng, pos, target, (rng.uniform(*size),) * 2, power=rng.uniform(*power))


def _fill_light(rng: np.random.Generator, scene: dict[str, Any], params: dict[str, Any], prob: float,
                scale: tuple[float, float] = (0.05, 0.3)) -> None:
    """With probability ``prob``, add a dim environment (sky or constant) so shadows are not pitch black."""
    if rng.random() >= prob:
        return
    s = float(rng.uniform(*scale))
    if rng.random() < 0.5:
        scene["fill"], ep = _envmap_emitter(rng, s)
        params["fill"] = {"type": "envmap", **ep}
    else:
        c = list(np.array(_random_colour(rng, 0.5, 1.0)) * s)
        scene["fill"] = {"type": "constant", "radiance": _rgb(c)}
        params["fill"] = {"type": "constant", "radiance": c}


def _maybe_dof(rng: np.random.Generator, prob: float, focus: float) -> dict[str, float] | None:
    if rng.random() >= prob:
        return None
    return {"aperture_radius": float(rng.uniform(0.01, 0.06)), "focus_distance": float(focus)}


# ----------------------------------------------------------------- families

def _family_dof(rng, w, h):
    scene, params = _floored(rng, 0.85, 0.6, backdrop_z=-6.0)
    # objects spread in depth along the view axis
    n = int(rng.integers(4, 8))
    zs = np.linspace(2.5, -4.5, n) + rng.uniform(-0.4, 0.4, n)
    xs = rng.uniform(-1.8, 1.8, n)
    objs = [_object(rng, np.array([x, z]), *_material(rng)) for x, z in zip(xs, zs)]
    params["objects"] = _add_objects(scene, objs)
    origin = np.array([rng.uniform(-0.8, 0.8), rng.uniform(0.8, 2.0), rng.uniform(6.5, 8.5)])
    target = np.array([0.0, 0.4, -1.0])
    focus_obj = int(rng.integers(0, n))
    fz = np.array([xs[focus_obj], 0.4, zs[focus_obj]])
    focus = float(np.linalg.norm(fz - origin))
    lens = {"aperture_radius": float(rng.uniform(0.05, 0.25)), "focus_distance": focus}
    fov = float(rng.uniform(30, 45))
    scene["sensor"] = _sensor(w, h, origin, target, fov, lens)
    params["camera"] = {"origin": _f(origin), "target": _f(target), "fov": fov, "focus_object": focus_obj, **lens}
    scene["light"], params["light"] = _square_area_light(rng, [-4, 4, -2], [4, 7, 4], [0, 0, 0], (0.5, 1.5), (0.8, 1.5))
    _fill_light(rng, scene, params, 0.6)
    return scene, params


def _family_soft_shadows(rng, w, h):
    scene, params = _floored(rng, 0.3, 0.5)
    objs = []
    pts = _place(rng, int(rng.integers(2, 5)), 1.6, 1.2)
    for p in pts:
        objs.append(_object(rng, p, *_material(rng)))
    # thin posts: long penumbrae
    for p in _place(rng, int(rng.integers(2, 6)), 2.0, 0.5, pts):
        bsdf, bp = _material(rng, weights={"diffuse": 1.0})
        objs.append(_object(rng, p, bsdf, bp, shape="cylinder", size=float(rng.uniform(0.06, 0.15))))
    params["objects"] = _add_objects(scene, objs)
    if rng.random() < 0.5:  # a slatted roof between light and floor
        y = float(rng.uniform(2.2, 3.0))
        n_slats = int(rng.integers(3, 7))
        bsdf, bp = _material(rng, weights={"diffuse": 1.0})
        slats = []
        for i, x in enumerate(np.linspace(-2.0, 2.0, n_slats)):
            scene[f"slat{i}"] = {"type": "cube", "to_world": _transform([x, y, 0.0], [0.12, 0.04, 2.5]), "bsdf": bsdf}
            slats.append(float(x))
        params["slats"] = {"y": y, "x": slats, "material": bp}
    size = (float(rng.uniform(0.8, 2.5)), float(rng.uniform(0.8, 2.5)))
    pos = np.array([rng.uniform(-3, 3), rng.uniform(4.5, 6.5), rng.uniform(-2, 3)])
    scene["light"], params["light"] = _area_light(rng, pos, [0, 0, 0], size, power=rng.uniform(0.8, 1.5))
    _fill_light(rng, scene, params, 0.4, (0.02, 0.12))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.5, 0], (6, 9), (15, 50),
                                                thinlens=_maybe_dof(rng, 0.2, 7.0))
    return scene, params


def _family_glossy(rng, w, h):
    scene, params = _floored(rng, 0.6, 0.6)
    weights = {"roughconductor": 0.5, "conductor": 0.1, "roughplastic": 0.25, "principled": 0.15}
    objs = [_object(rng, p, *_material(rng, weights=weights)) for p in _place(rng, int(rng.integers(3, 6)), 1.8, 1.3)]
    params["objects"] = _add_objects(scene, objs)
    for i in range(int(rng.integers(1, 3))):
        scene[f"light{i}"], params[f"light{i}"] = _square_area_light(rng, [-4, 3, -3], [4, 6, 4], [0, 0.5, 0],
                                                                     (0.3, 1.2), (0.5, 1.2))
    _fill_light(rng, scene, params, 0.7, (0.1, 0.5))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.5, 0], (5, 8), (10, 40),
                                                thinlens=_maybe_dof(rng, 0.15, 6.5))
    return scene, params


def _family_glass(rng, w, h):
    scene, params = _floored(rng, 0.5, 0.5)
    pts = _place(rng, int(rng.integers(2, 4)), 1.5, 1.4)
    objs = []
    for p in pts:
        kind = "dielectric" if rng.random() < 0.7 else "roughdielectric"
        objs.append(_object(rng, p, *_material(rng, kind), shape=str(rng.choice(["sphere", "sphere", "sphere", "cube"]))))
    for p in _place(rng, int(rng.integers(0, 3)), 2.0, 1.2, pts):
        objs.append(_object(rng, p, *_material(rng)))
    params["objects"] = _add_objects(scene, objs)
    # a smallish light: visible caustics; not too small, or a 1024-spp reference stays speckled
    pos = np.array([rng.uniform(-2.5, 2.5), rng.uniform(3, 5), rng.uniform(-2, 2)])
    scene["light"], params["light"] = _sphere_light(rng, pos, float(rng.uniform(0.3, 0.7)), [0, 0, 0],
                                                    power=rng.uniform(0.8, 1.5))
    # always a fill: what is seen through the glass is then mostly the (easy) environment
    _fill_light(rng, scene, params, 1.0, (0.1, 0.4))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.5, 0], (5, 8), (20, 55))
    return scene, params


def _family_textured(rng, w, h):
    scene, params = _floored(rng, 1.0, 1.0, backdrop_z=-3.0)
    objs = []
    for p in _place(rng, int(rng.integers(3, 6)), 1.8, 1.2):
        bsdf, bp = _material(rng, "textured")
        if rng.random() < 0.3:  # glossy coat over a texture
            bsdf = {"type": "roughplastic", "diffuse_reflectance": bsdf["reflectance"],
                    "alpha": float(rng.uniform(0.05, 0.3))}
            bp["bsdf"] = "roughplastic"
        objs.append(_object(rng, p, bsdf, bp, shape=str(rng.choice(["sphere", "cube", "cube"]))))
    params["objects"] = _add_objects(scene, objs)
    scene["light"], params["light"] = _square_area_light(rng, [-4, 4, 0], [4, 6, 4], [0, 0, 0], (0.5, 2.0), (0.8, 1.3))
    _fill_light(rng, scene, params, 0.6, (0.1, 0.4))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.6, 0], (5.5, 9), (10, 45),
                                                thinlens=_maybe_dof(rng, 0.2, 7.0))
    return scene, params


def _family_envmap(rng, w, h):
    scene, params = _floored(rng, 0.5)
    objs = [_object(rng, p, *_material(rng)) for p in _place(rng, int(rng.integers(3, 7)), 2.0, 1.1)]
    params["objects"] = _add_objects(scene, objs)
    scene["env"], params["env"] = _envmap_emitter(rng, float(rng.uniform(0.6, 1.5)))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.5, 0], (5, 9), (5, 35), azimuth_deg=(-180, 180),
                                                thinlens=_maybe_dof(rng, 0.2, 7.0))
    return scene, params


def _family_indirect(rng, w, h):
    """A closed room; the light faces the ceiling from behind a partition the camera cannot see past."""
    scene, params = _base(), {}
    hw, hh, hd = float(rng.uniform(3, 4.5)), float(rng.uniform(2.2, 3.0)), float(rng.uniform(3.5, 5))
    wall_mat, wp = _material(rng, weights={"diffuse": 0.8, "textured": 0.2})
    walls = {
        "floor": _transform([0, 0, 0], [hw, hd, 1], rotate_x=-90),
        "ceiling": _transform([0, 2 * hh, 0], [hw, hd, 1], rotate_x=90),
        "back": _transform([0, hh, -hd], [hw, hh, 1]),
        "front": _transform([0, hh, hd], [hw, hh, 1], rotate_y=180),
        "left": _transform([-hw, hh, 0], [hd, hh, 1], rotate_y=90),
        "right": _transform([hw, hh, 0], [hd, hh, 1], rotate_y=-90),
    }
    floor_mat, fp = _material(rng, weights={"diffuse": 0.5, "textured": 0.5})
    for name, tw in walls.items():
        if name == "left" and rng.random() < 0.5:
            bsdf, bp = _material(rng, "diffuse")  # a coloured wall: colour bleeding
            params["left_wall"] = bp
        else:
            bsdf = floor_mat if name == "floor" else wall_mat
        scene[f"wall_{name}"] = {"type": "rectangle", "to_world": tw, "bsdf": bsdf}
    params["room"] = {"half_width": hw, "half_height": hh, "half_depth": hd, "walls": wp, "floor": fp}
    # partition across the back third of the room, lower than the ceiling; light behind it, facing up
    pz = float(-hd + rng.uniform(1.0, 1.6))
    ph = float(rng.uniform(1.2, 1.7)) * hh
    part_mat, pp = _material(rng, weights={"diffuse": 1.0})
    scene["partition"] = {"type": "cube", "to_world": _transform([0, ph / 2, pz], [hw, ph / 2, 0.08]),
                          "bsdf": part_mat}
    lz = (pz + -hd) / 2
    lsize = (hw * 0.8, (pz + hd) * 0.3)
    target = np.array([0.0, 2 * hh, lz])
    lpos = np.array([0.0, ph * 0.5, lz])
    scene["light"], params["light"] = _area_light(rng, lpos, target, lsize, power=rng.uniform(8, 16))
    params["partition"] = {"z": pz, "height": ph, "material": pp}
    objs = [_object(rng, np.array([p[0] * hw / 2.2, p[1] * 0.6 + 0.8]), *_material(rng))
            for p in _place(rng, int(rng.integers(2, 5)), 1.8, 1.3)]
    params["objects"] = _add_objects(scene, objs)
    # camera near the front wall, below the partition top's sight line: the light is never in view
    origin = np.array([rng.uniform(-hw * 0.5, hw * 0.5), rng.uniform(0.6, min(1.2, ph * 0.6)), hd - 0.3])
    target = np.array([rng.uniform(-1, 1), rng.uniform(0.2, 0.8), pz])
    fov = float(rng.uniform(45, 65))
    scene["sensor"] = _sensor(w, h, origin, target, fov)
    params["camera"] = {"origin": _f(origin), "target": _f(target), "fov": fov}
    return scene, params


def _family_motion(rng, w, h):
    scene, params = _floored(rng, 0.6, 0.5)
    pts = _place(rng, int(rng.integers(2, 5)), 1.8, 1.3)
    objs, motion = [], []
    n_moving = max(1, int(rng.integers(1, len(pts) + 1)))
    for i, p in enumerate(pts):
        shape = "sphere" if i < n_moving and rng.random() < 0.6 else ("cube" if i < n_moving else None)
        d, op = _object(rng, p, *_material(rng), shape=shape)
        objs.append((d, op))
        if i < n_moving:
            vel = rng.uniform(-1, 1, 3) * np.array([1.2, 0.5, 0.6])
            vel[0] += np.sign(vel[0]) * 0.4  # mostly sideways: visible blur on screen
            spin = float(rng.uniform(-90, 90)) if shape == "cube" else 0.0
            op["velocity"], op["spin_deg"] = _f(vel), spin
            motion.append({"key": f"obj{i}", "shape": shape, "velocity": _f(vel), "spin_deg": spin,
                           "center": op["center"], "radius": op.get("radius"), "half_size": op.get("half_size"),
                           "rotate_y": op.get("rotate_y", 0.0)})
    params["objects"] = _add_objects(scene, objs)
    scene["light"], params["light"] = _square_area_light(rng, [-4, 4, -1], [4, 6, 4], [0, 0, 0], (0.5, 1.5), (0.8, 1.3))
    _fill_light(rng, scene, params, 0.6, (0.05, 0.3))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.5, 0], (5.5, 8), (10, 35), azimuth_deg=(-25, 25))
    params["motion"] = motion
    return scene, params, motion


# ----------------------------------------------------------------- families added for issue 12 (more variety)

def _family_thin(rng, w, h):
    """Thin geometry: a lattice of bars (a fence or grid) and loose wires, some of them in front of objects."""
    scene, params = _floored(rng, 0.5, 0.7)
    objs = [_object(rng, p, *_material(rng)) for p in _place(rng, int(rng.integers(1, 4)), 1.6, 1.3)]
    params["objects"] = _add_objects(scene, objs)
    bar_bsdf, bar_p = _material(rng, weights={"diffuse": 0.5, "roughconductor": 0.3, "roughplastic": 0.2})
    # a lattice: vertical and horizontal bars in a plane between the objects and the camera
    gz = float(rng.uniform(0.8, 2.2))
    half_t = float(rng.uniform(0.006, 0.03))            # bar half thickness: a pixel or less at 128 px
    nx, ny = int(rng.integers(4, 16)), int(rng.integers(0, 10))
    top = float(rng.uniform(1.2, 2.8))
    xs = np.linspace(-2.2, 2.2, nx) + rng.uniform(-0.05, 0.05, nx)
    ys = np.linspace(0.15, top, ny) if ny else np.zeros(0)
    for i, x in enumerate(xs):
        scene[f"bar_v{i}"] = {"type": "cube", "to_world": _transform([x, top / 2, gz], [half_t, top / 2, half_t]),
                              "bsdf": bar_bsdf}
    for j, y in enumerate(ys):
        scene[f"bar_h{j}"] = {"type": "cube", "to_world": _transform([0.0, y, gz], [2.3, half_t, half_t]),
                              "bsdf": bar_bsdf}
    params["lattice"] = {"z": gz, "half_thickness": half_t, "x": _f(xs), "y": _f(ys), "material": bar_p}
    # loose wires: thin open cylinders between random points
    wires = []
    wire_bsdf, wire_p = _material(rng, weights={"diffuse": 0.4, "conductor": 0.2, "roughconductor": 0.4})
    for k in range(int(rng.integers(3, 12))):
        p0 = rng.uniform([-2.5, 0.05, -2.5], [2.5, 2.5, 2.5])
        p1 = p0 + rng.normal(0, 1.5, 3)
        p1[1] = abs(p1[1])
        r = float(rng.uniform(0.004, 0.025))
        scene[f"wire{k}"] = {"type": "cylinder", "p0": _f(p0), "p1": _f(p1), "radius": r, "bsdf": wire_bsdf}
        wires.append({"p0": _f(p0), "p1": _f(p1), "radius": r})
    params["wires"] = {"wires": wires, "material": wire_p}
    scene["light"], params["light"] = _square_area_light(rng, [-3, 4, -2], [3, 6.5, 3], [0, 0, 0],
                                                         (0.3, 1.5), (0.8, 1.4))
    _fill_light(rng, scene, params, 0.8, (0.1, 0.5))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.7, 0], (5.5, 8.5), (8, 35),
                                                thinlens=_maybe_dof(rng, 0.15, 6.0))
    return scene, params


def _family_many_lights(rng, w, h):
    """Many small coloured spherical lights (8-40) and at most a dim fill: light-selection noise."""
    scene, params = _floored(rng, 0.5, 0.6)
    pts = _place(rng, int(rng.integers(2, 6)), 1.8, 1.2)
    objs = [_object(rng, p, *_material(rng)) for p in pts]
    params["objects"] = _add_objects(scene, objs)
    n = int(rng.integers(8, 41))
    total = float(rng.uniform(0.8, 1.5))
    lights = []
    for i in range(n):
        pos = rng.uniform([-3.0, 0.3, -3.0], [3.0, 3.5, 3.0])
        radius = float(rng.uniform(0.03, 0.12))
        d, lp = _sphere_light(rng, pos, radius, [pos[0], 0.0, pos[2]], power=total * 4.0 / n)
        colour = np.array(_random_colour(rng, 0.3, 1.0))
        colour = colour / colour.max()
        d["emitter"]["radiance"] = _rgb(np.asarray(lp["radiance"]) * colour)
        lp["radiance"] = _f(np.asarray(lp["radiance"]) * colour)
        scene[f"light{i}"] = d
        lights.append(lp)
    params["lights"] = lights
    _fill_light(rng, scene, params, 0.5, (0.02, 0.1))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.6, 0], (5.5, 9), (10, 40))
    return scene, params


def _hifreq_texture(rng) -> tuple[dict[str, Any], dict[str, Any]]:
    """A checkerboard or striped/dotted bitmap at a high uv scale (many cycles per pixel far away)."""
    if rng.random() < 0.5:
        return _checker_texture(rng, float(rng.choice([32.0, 64.0, 128.0, 256.0])))
    return _bitmap_texture(rng, str(rng.choice(["stripes", "dots", "bricks", "noise"])),
                           float(rng.choice([6.0, 12.0, 24.0, 48.0])))


def _family_hifreq(rng, w, h):
    """High-frequency textures at several scales on every surface, seen at grazing angles (moire, aliasing)."""
    scene, params = _base(), {}
    tex, tp = _hifreq_texture(rng)
    scene["floor"] = {"type": "rectangle", "to_world": _transform([0, 0, 0], [12.0, 12.0, 1.0], rotate_x=-90),
                      "bsdf": {"type": "diffuse", "reflectance": tex}}
    params["floor"] = {"size": 12.0, "material": {"bsdf": "diffuse", **tp}}
    tex, tp = _hifreq_texture(rng)
    scene["backdrop"] = {"type": "rectangle", "to_world": _transform([0, 6.0, -4.0], [12.0, 6.0, 1.0]),
                         "bsdf": {"type": "diffuse", "reflectance": tex}}
    params["backdrop"] = {"z": -4.0, "material": {"bsdf": "diffuse", **tp}}
    objs = []
    for p in _place(rng, int(rng.integers(2, 5)), 1.8, 1.2):
        tex, tp = _hifreq_texture(rng)
        bsdf: dict[str, Any] = {"type": "diffuse", "reflectance": tex}
        if rng.random() < 0.3:
            bsdf = {"type": "roughplastic", "diffuse_reflectance": tex, "alpha": float(rng.uniform(0.05, 0.3))}
        objs.append(_object(rng, p, bsdf, {"bsdf": bsdf["type"], **tp}, shape=str(rng.choice(["sphere", "cube"]))))
    params["objects"] = _add_objects(scene, objs)
    scene["light"], params["light"] = _square_area_light(rng, [-4, 4, 0], [4, 6, 4], [0, 0, 0], (0.5, 2.0), (0.8, 1.3))
    _fill_light(rng, scene, params, 0.7, (0.1, 0.4))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.4, 0], (5, 10), (3, 20), fov=(30, 55),
                                                thinlens=_maybe_dof(rng, 0.15, 7.0))
    return scene, params


def _family_mixed(rng, w, h):
    """Mixed materials in one scene: at least one rough conductor, one dielectric and one diffuse object."""
    scene, params = _floored(rng, 0.5, 0.6)
    pts = _place(rng, int(rng.integers(4, 8)), 2.0, 1.1)
    kinds = ["roughconductor", str(rng.choice(["dielectric", "roughdielectric"])), "diffuse"]
    kinds += [str(k) for k in rng.choice(["roughplastic", "principled", "textured", "conductor", "roughconductor",
                                          "roughdielectric", "diffuse"], size=len(pts) - 3)]
    order = rng.permutation(len(pts))
    objs = [_object(rng, pts[int(i)], *_material(rng, kinds[k])) for k, i in enumerate(order)]
    params["objects"] = _add_objects(scene, objs)
    for i in range(int(rng.integers(1, 3))):
        scene[f"light{i}"], params[f"light{i}"] = _square_area_light(rng, [-4, 3.5, -3], [4, 6, 4], [0, 0.5, 0],
                                                                     (0.3, 1.2), (0.6, 1.2))
    _fill_light(rng, scene, params, 0.8, (0.1, 0.4))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.5, 0], (5, 8.5), (10, 40),
                                                thinlens=_maybe_dof(rng, 0.15, 6.5))
    return scene, params


def _family_hard_lights(rng, w, h):
    """Delta lights only (a directional sun and 0-2 spot lights) plus a fill: hard-edged shadows and light pools."""
    scene, params = _floored(rng, 0.5, 0.6)
    pts = _place(rng, int(rng.integers(2, 5)), 1.7, 1.2)
    objs = [_object(rng, p, *_material(rng)) for p in pts]
    for p in _place(rng, int(rng.integers(0, 4)), 2.0, 0.5, pts):  # posts: long shadows
        objs.append(_object(rng, p, *_material(rng, "diffuse"), shape="cylinder", size=float(rng.uniform(0.05, 0.12))))
    params["objects"] = _add_objects(scene, objs)
    el, az = float(rng.uniform(15, 70)), float(rng.uniform(0, 360))
    d = -np.array([math.cos(math.radians(el)) * math.cos(math.radians(az)), math.sin(math.radians(el)),
                   math.cos(math.radians(el)) * math.sin(math.radians(az))])
    irr = float(rng.uniform(1.5, 3.5)) * (1.0 + 0.15 * rng.uniform(-1, 1, 3)) * np.array([1.0, 0.95, 0.85])
    scene["sun"] = {"type": "directional", "direction": _f(d), "irradiance": _rgb(irr)}
    params["sun"] = {"elevation": el, "azimuth": az, "irradiance": _f(irr)}
    spots = []
    for i in range(int(rng.integers(0, 3))):
        pos = np.array([rng.uniform(-3, 3), rng.uniform(3, 5), rng.uniform(-2, 3)])
        target = np.array([rng.uniform(-1.5, 1.5), 0.0, rng.uniform(-1.5, 1.5)])
        cutoff = float(rng.uniform(12, 35))
        dist2 = float(np.sum((target - pos) ** 2))
        intensity = float(rng.uniform(1.0, 3.0)) * dist2 * np.array(_random_colour(rng, 0.5, 1.0))
        scene[f"spot{i}"] = {"type": "spot", "to_world": _look_at(pos, target, _up_for(target - pos)),
                             "intensity": _rgb(intensity), "cutoff_angle": cutoff,
                             "beam_width": cutoff * float(rng.uniform(0.5, 0.9))}
        spots.append({"position": _f(pos), "target": _f(target), "cutoff": cutoff, "intensity": _f(intensity)})
    params["spots"] = spots
    _fill_light(rng, scene, params, 1.0, (0.05, 0.25))
    scene["sensor"], params["camera"] = _camera(rng, w, h, [0, 0.5, 0], (5.5, 9), (10, 45), azimuth_deg=(-60, 60))
    return scene, params


def _family_window_room(rng, w, h):
    """A closed room lit only through a window in one wall by a procedural sky with a sun: a beam and bounces."""
    scene, params = _base(), {}
    hw, hh, hd = float(rng.uniform(2.5, 4.0)), float(rng.uniform(1.6, 2.4)), float(rng.uniform(3.0, 4.5))
    wall_mat, wp = _material(rng, weights={"diffuse": 0.8, "textured": 0.2})
    floor_mat, fp = _material(rng, weights={"diffuse": 0.4, "textured": 0.4, "roughplastic": 0.2})
    rects = {
        "floor": (_transform([0, 0, 0], [hw, hd, 1], rotate_x=-90), floor_mat),
        "ceiling": (_transform([0, 2 * hh, 0], [hw, hd, 1], rotate_x=90), wall_mat),
        "back": (_transform([0, hh, -hd], [hw, hh, 1]), wall_mat),
        "front": (_transform([0, hh, hd], [hw, hh, 1], rotate_y=180), wall_mat),
        "right": (_transform([hw, hh, 0], [hd, hh, 1], rotate_y=-90), wall_mat),
    }
    # the left wall (x = -hw) is four panels around a window opening
    wz, wy = float(rng.uniform(-hd * 0.5, hd * 0.5)), float(rng.uniform(hh * 0.6, hh * 1.2))
    ww, wh = float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.4, 0.9))
    z0, z1, y0, y1 = wz - ww, wz + ww, wy - wh, wy + wh
    panels = {"below": (-hd, hd, 0.0, y0), "above": (-hd, hd, y1, 2 * hh),
              "side0": (-hd, z0, y0, y1), "side1": (z1, hd, y0, y1)}
    for name, (za, zb, ya, yb) in panels.items():
        rects[f"left_{name}"] = (_transform([-hw, (ya + yb) / 2, (za + zb) / 2], [(zb - za) / 2, (yb - ya) / 2, 1],
                                            rotate_y=90), wall_mat)
    for name, (tw, bsdf) in rects.items():
        scene[f"wall_{name}"] = {"type": "rectangle", "to_world": tw, "bsdf": bsdf}
    params["room"] = {"half_width": hw, "half_height": hh, "half_depth": hd, "walls": wp, "floor": fp,
                      "window": {"z": wz, "y": wy, "half_width": ww, "half_height": wh}}
    objs = [_object(rng, np.array([p[0] * hw / 2.5, p[1] * hd / 2.5]), *_material(rng))
            for p in _place(rng, int(rng.integers(2, 5)), 1.8, 1.3)]
    params["objects"] = _add_objects(scene, objs)
    scene["env"], params["env"] = _envmap_emitter(rng, float(rng.uniform(3.0, 8.0)))
    origin = np.array([rng.uniform(0.2, hw * 0.8), rng.uniform(0.8, min(1.6, hh * 1.2)), rng.uniform(hd * 0.4, hd - 0.3)])
    target = np.array([-hw * rng.uniform(0.2, 0.9), rng.uniform(0.3, hh), rng.uniform(-hd * 0.6, 0.0)])
    fov = float(rng.uniform(45, 65))
    scene["sensor"] = _sensor(w, h, origin, target, fov)
    params["camera"] = {"origin": _f(origin), "target": _f(target), "fov": fov}
    return scene, params


_BUILDERS: dict[str, Callable] = {
    "dof": _family_dof, "soft_shadows": _family_soft_shadows, "glossy": _family_glossy, "glass": _family_glass,
    "textured": _family_textured, "envmap": _family_envmap, "indirect": _family_indirect, "motion": _family_motion,
    "thin": _family_thin, "many_lights": _family_many_lights, "hifreq": _family_hifreq, "mixed": _family_mixed,
    "hard_lights": _family_hard_lights, "window_room": _family_window_room,
}


def make_scene(family: str, seed: int, width: int, height: int) -> SceneSpec:
    """Build scene ``family`` with randomisation ``seed`` at ``width`` x ``height`` pixels.

    The same (family, seed) gives the same scene at any resolution (the
    resolution only sets the film). Raises SceneError for an unknown family
    or a non-positive size.
    """
    if family not in _BUILDERS:
        raise SceneError(f"unknown scene family {family!r}; known: {', '.join(FAMILIES)}")
    if int(width) < 1 or int(height) < 1:
        raise SceneError(f"scene size must be positive, got {width}x{height}")
    rng = np.random.default_rng([int(seed), FAMILIES.index(family)])
    out = _BUILDERS[family](rng, int(width), int(height))
    motion: list[dict[str, Any]] = []
    if len(out) == 3:
        scene, params, motion = out
    else:
        scene, params = out
    params = {"family": family, "seed": int(seed), "width": int(width), "height": int(height), **params}
    return SceneSpec(family, int(seed), int(width), int(height), scene, _jsonable(params),
                     MOTION_TIME_STRATA if motion else 1, motion)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj)
    if isinstance(obj, (np.integer, int)) and not isinstance(obj, bool):
        return int(obj)
    return obj


# ----------------------------------------------------------------- motion

def _make_set_time(scene: Any, motion: list[dict[str, Any]]) -> Callable[[float], None]:
    mi = _mi()
    params = mi.traverse(scene)
    base_vertices = {}
    for m in motion:
        if m["shape"] == "cube":
            key = f"{m['key']}.vertex_positions"
            base_vertices[key] = np.array(params[key], dtype=np.float64).reshape(-1, 3)

    def set_time(t: float) -> None:
        """Move every moving object to its pose at shutter time t in [0, 1) (centred: t=0.5 is the base pose)."""
        if not 0.0 <= t < 1.0 + 1e-9:
            raise ValueError(f"shutter time {t} outside [0, 1)")
        s = float(t) - 0.5
        for m in motion:
            offset = np.asarray(m["velocity"]) * s
            if m["shape"] == "sphere":
                c = np.asarray(m["center"]) + offset
                params[f"{m['key']}.to_world"] = mi.Transform4f(
                    mi.ScalarTransform4f().translate(_f(c)).scale(float(m["radius"])).matrix)
            else:
                key = f"{m['key']}.vertex_positions"
                v = base_vertices[key]
                centre = np.asarray(m["center"])
                ang = math.radians(m["spin_deg"] * s)
                rot = np.array([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
                moved = (v - centre) @ rot.T + centre + offset
                params[key] = mi.Float(moved.astype(np.float32).ravel())
        params.update()

    return set_time
