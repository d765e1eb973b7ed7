"""``lbf render``: render a user's Mitsuba 3 XML scene into the lbf buffer format.

The scene's XML is rewritten before loading (the file itself is never touched):
every sensor's film becomes an ``hdrfilm`` with a ``box`` reconstruction
filter at the sensor's resolution (or ``--res W H``), its sampler becomes
``independent``, and the scene integrator is replaced by ``lbf_features``
keeping the integrator's ``max_depth`` (8 when it names none; ``--max-depth``
overrides). Relative paths (meshes, textures) resolve against the scene's folder.
A scene with several sensors renders sensor 0 (``--sensor INDEX`` picks another)
and says so on stderr.

Outputs are checked before any work (lbf.fsutil.check_outputs): not the scene
file, not each other, no overwrite without ``--force``, ``.exr`` names.
``--seed`` is in 0..SEED_MAX (the reference uses seed + 1; sampler seeds are
32-bit) and the header stores it exactly.
"""
from __future__ import annotations

from lbf.errors import LbfError

import argparse
import re
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from lbf.config import add_config_arguments, config_from_args

DEFAULT_MAX_DEPTH = 8
#: Largest --seed: the renderer's pass seeds are 32-bit and the reference uses seed + 1.
SEED_MAX = 2 ** 32 - 2
# Film properties that keep their meaning on an hdrfilm; everything else is dropped.
_FILM_KEEP = {"width", "height", "crop_offset_x", "crop_offset_y", "crop_width", "crop_height"}
_FILM_CROP = {"crop_offset_x", "crop_offset_y", "crop_width", "crop_height"}


class RenderInputError(LbfError, ValueError):
    """Bad user input (file, XML, options): reported as one line, exit code 2."""


@dataclass(frozen=True)
class RenderConfig:
    """Options of ``lbf render`` (every field is a command-line flag)."""

    spp: int = field(default=8, metadata={"help": "samples per pixel of the noisy buffers (even, >= 2)"})
    out: Optional[str] = field(default=None, metadata={"help": "output buffer file, e.g. scene_spp8.exr (required)"})
    ref_spp: Optional[int] = field(default=None, metadata={
        "help": "also render a reference with this many samples per pixel (needs --ref-out)"})
    ref_out: Optional[str] = field(default=None, metadata={"help": "reference output file (needs --ref-spp)"})
    ref_pass_spp: int = field(default=128, metadata={"help": "samples per pixel per reference pass"})
    res: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "override the resolution: --res W H (default: the scene film's)"})
    seed: int = field(default=0, metadata={"help": "random seed (the reference uses seed + 1)"})
    samples: bool = field(default=False, metadata={
        "help": "also write per-sample records (RPF input) to <out>.samples.npz"})
    max_depth: Optional[int] = field(default=None, metadata={
        "help": "maximum path depth (default: the scene integrator's max_depth, else 8; -1 = unbounded)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar for the reference"})
    force: bool = field(default=False, metadata={"help": "overwrite existing output files"})
    sensor: int = field(default=0, metadata={"help": "index of the sensor to render when the scene has several"})
    adaptive: Optional[str] = field(default=None, metadata={
        "help": "adaptive sampling strategy: uniform, threshold (Cycles-style), or any method with an error "
                "estimate (lbf, sure, ...); --spp is then the mean budget per pixel (see docs/adaptive.md)"})
    initial_spp: int = field(default=4, metadata={"help": "adaptive: uniform samples per pixel of the first pass"})
    iterations: int = field(default=1, metadata={"help": "adaptive: estimate-and-sample rounds after the first pass"})
    max_spp: Optional[int] = field(default=None, metadata={
        "help": "adaptive: per-pixel maximum sample count (default 4 x --spp)"})
    clip_quantile: Optional[float] = field(default=None, metadata={
        "help": "adaptive: clip a method strategy's error map at this quantile of the image before smoothing "
                "(0 < q <= 1; 1 = no clip; default lbf.sampling.DEFAULT_CLIP_QUANTILE, docs/adaptive.md)"})
    sample_map: Optional[str] = field(default=None, metadata={
        "help": "adaptive: also write the final per-pixel sample counts as a PNG picture"})
    workers: int = field(default=1, metadata={
        "help": "local processes rendering the reference's passes (> 1: split into tasks, same pixels)"})
    ray_address: str = field(default="", metadata={
        "help": "render the reference's passes as tasks on the Ray cluster at this address (host:port or "
                "'auto'); the scene file must exist at the same path on every node (docs/cluster.md)"})
    ref_task_spp: int = field(default=512, metadata={
        "help": "samples per pixel of one reference task with --workers/--ray-address (whole passes)"})


def validate_config(cfg: RenderConfig) -> RenderConfig:
    """Raise RenderInputError on inconsistent options; return cfg."""
    from lbf.buffers import BufferError, validate_spp

    try:
        validate_spp(cfg.spp, "--spp")
    except BufferError as exc:
        raise RenderInputError(str(exc)) from None
    if not cfg.out:
        raise RenderInputError("--out FILE.exr is required")
    if (cfg.ref_spp is None) != (cfg.ref_out is None):
        raise RenderInputError("--ref-spp and --ref-out go together")
    if cfg.ref_spp is not None and cfg.ref_spp < 1:
        raise RenderInputError(f"--ref-spp must be >= 1, got {cfg.ref_spp}")
    if cfg.ref_pass_spp < 1:
        raise RenderInputError(f"--ref-pass-spp must be >= 1, got {cfg.ref_pass_spp}")
    if cfg.workers < 1:
        raise RenderInputError(f"--workers must be >= 1, got {cfg.workers}")
    if cfg.ref_task_spp < 0:
        raise RenderInputError(f"--ref-task-spp must be >= 0, got {cfg.ref_task_spp}")
    if cfg.res is not None and (len(cfg.res) != 2 or min(cfg.res) < 1):
        raise RenderInputError(f"--res takes two positive integers W H, got {' '.join(map(str, cfg.res))}")
    if cfg.max_depth is not None and cfg.max_depth < 1 and cfg.max_depth != -1:
        raise RenderInputError(f"--max-depth must be >= 1 or -1, got {cfg.max_depth}")
    if not 0 <= cfg.seed <= SEED_MAX:
        raise RenderInputError(f"--seed must be in 0..{SEED_MAX}, got {cfg.seed}")
    if cfg.sensor < 0:
        raise RenderInputError(f"--sensor must be >= 0, got {cfg.sensor}")
    if cfg.adaptive is None:
        if cfg.sample_map:
            raise RenderInputError("--sample-map needs --adaptive")
        if cfg.clip_quantile is not None:
            raise RenderInputError("--clip-quantile needs --adaptive")
        return cfg
    if cfg.clip_quantile is not None and not 0.0 < cfg.clip_quantile <= 1.0:
        raise RenderInputError(f"--clip-quantile must be in (0, 1], got {cfg.clip_quantile}")
    from lbf.errors import UsageError
    from lbf.sampling import check_adaptive_budget, check_strategy

    try:
        check_strategy(cfg.adaptive)
        check_adaptive_budget(cfg.spp, cfg.initial_spp, cfg.iterations, cfg.max_spp)
    except UsageError as exc:
        raise RenderInputError(str(exc)) from None
    if cfg.samples:
        raise RenderInputError("--samples cannot be combined with --adaptive (per-pixel counts differ)")
    return cfg


def check_paths(scene_path: Path, cfg: RenderConfig) -> None:
    """Refuse outputs that are the scene, each other, existing (without --force) or not .exr."""
    from lbf.exr import samples_path
    from lbf.fsutil import check_outputs

    if not scene_path.exists():
        raise RenderInputError(f"{scene_path}: no such file")
    outputs = [("--out", cfg.out, (".exr",))]
    if cfg.ref_out is not None:
        outputs.append(("--ref-out", cfg.ref_out, (".exr",)))
    # the sidecar is written with --samples and removed without it: it is an output either way
    outputs.append(("--out's per-sample sidecar", samples_path(cfg.out), ()))
    if cfg.sample_map is not None:
        outputs.append(("--sample-map", cfg.sample_map, (".png",)))
    check_outputs(outputs, [scene_path], cfg.force)


# ------------------------------------------------------------------ XML rewriting

def _defaults(root: ET.Element) -> dict[str, str]:
    return {d.get("name", ""): d.get("value", "") for d in root.findall("default")}


def _resolve(value: str, defaults: dict[str, str], what: str) -> str:
    def sub(m: re.Match) -> str:
        if m.group(1) not in defaults:
            raise RenderInputError(f"{what} refers to ${m.group(1)}, which has no <default>")
        return defaults[m.group(1)]

    return re.sub(r"\$(\w+)", sub, value)


def scene_max_depth(root: ET.Element) -> int | None:
    """max_depth named by the scene's (possibly nested) integrator, or None."""
    integ = root.find("integrator")
    if integ is None:
        return None
    for el in integ.iter("integer"):
        if el.get("name") == "max_depth":
            value = _resolve(el.get("value", ""), _defaults(root), "integrator max_depth")
            try:
                return int(value)
            except ValueError:
                raise RenderInputError(f"integrator max_depth {value!r} is not an integer") from None
    return None


def rewrite_scene(text: str, *, res: tuple[int, int] | None, max_depth: int, spp: int,
                  where: str = "scene") -> str:
    """The scene XML with box-filtered hdrfilm, independent sampler and lbf_features integrator."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RenderInputError(f"{where}: XML error: {exc}") from None
    if root.tag != "scene":
        raise RenderInputError(f"{where}: root element is <{root.tag}>, expected <scene>")
    sensors = root.findall("sensor")
    if not sensors:
        if root.find("include") is not None:
            raise RenderInputError(f"{where}: no <sensor> in the file itself (sensors from <include> "
                                   "cannot be rewritten); move the sensor into the scene file")
        raise RenderInputError(f"{where}: the scene has no sensor")
    for sensor in sensors:
        _rewrite_sensor(sensor, res, spp)

    for old in root.findall("integrator"):
        root.remove(old)
    from lbf.datagen.integrator import INTEGRATOR_NAME  # needs a Mitsuba variant set

    integ = ET.Element("integrator", {"type": INTEGRATOR_NAME})
    ET.SubElement(integ, "integer", {"name": "max_depth", "value": str(int(max_depth))})
    root.insert(0, integ)
    return ET.tostring(root, encoding="unicode")


def _rewrite_sensor(sensor: ET.Element, res: tuple[int, int] | None, spp: int) -> None:
    """In place: box-filtered hdrfilm (keeping size and crop) and an independent sampler."""
    film = sensor.find("film")
    kept = []
    if film is not None:
        kept = [c for c in film if c.get("name") in _FILM_KEEP and not (res and c.get("name") in _FILM_CROP)]
        sensor.remove(film)
    new_film = ET.SubElement(sensor, "film", {"type": "hdrfilm"})
    for c in kept:
        if res and c.get("name") in ("width", "height"):
            continue
        new_film.append(c)
    if res:
        ET.SubElement(new_film, "integer", {"name": "width", "value": str(int(res[0]))})
        ET.SubElement(new_film, "integer", {"name": "height", "value": str(int(res[1]))})
    ET.SubElement(new_film, "rfilter", {"type": "box"})

    for old in sensor.findall("sampler"):
        sensor.remove(old)
    sampler = ET.SubElement(sensor, "sampler", {"type": "independent"})
    ET.SubElement(sampler, "integer", {"name": "sample_count", "value": str(int(spp))})


def _mitsuba_message(exc: Exception) -> str:
    """Mitsuba's error text without its [file.cpp:123] tags, on one line."""
    msg = re.sub(r"\[[\w.]+:\d+\]\s*", "", str(exc))  # drop Mitsuba's [file.cpp:123] tags
    msg = msg.replace("At string (line", "at (line")  # we load the rewritten text, not the file
    return " ".join(msg.split())


def load_scene(path: Path, cfg: RenderConfig):
    """(mi.Scene, max_depth) of the user's scene rewritten per cfg; RenderInputError on bad input."""
    import mitsuba as mi

    if not path.exists():
        raise RenderInputError(f"{path}: no such file")
    if not path.is_file():
        raise RenderInputError(f"{path}: not a regular file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise RenderInputError(f"{path}: cannot read ({exc})") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RenderInputError(f"{path}: XML error: {exc}") from None
    max_depth = cfg.max_depth
    if max_depth is None:
        max_depth = scene_max_depth(root)
        if max_depth is None:
            max_depth = DEFAULT_MAX_DEPTH
        elif max_depth < 1 and max_depth != -1:
            raise RenderInputError(f"{path}: scene integrator max_depth {max_depth} (need >= 1 or -1)")
    xml = rewrite_scene(text, res=tuple(cfg.res) if cfg.res else None, max_depth=max_depth, spp=cfg.spp,
                        where=str(path))
    mi.file_resolver().prepend(str(path.resolve().parent))
    try:
        # optimize=False: Mitsuba's object merging orders shapes and emitters by Python string hashes,
        # so the same scene and seed would render differently under another PYTHONHASHSEED
        scene = mi.load_string(xml, optimize=False)
    except RuntimeError as exc:  # Mitsuba raises RuntimeError for XML/plugin errors
        raise RenderInputError(f"{path}: {_mitsuba_message(exc)}") from None
    n = len(scene.sensors())
    if not n:
        raise RenderInputError(f"{path}: the scene has no sensor")
    if cfg.sensor >= n:
        raise RenderInputError(f"--sensor {cfg.sensor}: the scene has {n} sensor{'s' if n > 1 else ''} (0..{n - 1})")
    return scene, max_depth


def render(scene_path: str | Path, cfg: RenderConfig) -> dict[str, object]:
    """Render per cfg and write the files; returns a summary dict. Raises RenderInputError on bad input."""
    from lbf.datagen.mitsuba_setup import init_mitsuba
    from lbf import exr

    validate_config(cfg)
    path = Path(scene_path)
    check_paths(path, cfg)
    init_mitsuba()
    import lbf.datagen.integrator  # noqa: F401  (registers lbf_features before the scene loads)
    from lbf.datagen.renderer import render_buffers, render_reference

    scene, max_depth = load_scene(path, cfg)
    sensors = scene.sensors()
    sensor_name = sensors[cfg.sensor].id()
    if len(sensors) > 1:
        names = ", ".join(f"{i} {s.id()!r}" for i, s in enumerate(sensors))
        print(f"lbf render: the scene has {len(sensors)} sensors ({names}); rendering sensor {cfg.sensor} "
              f"{sensor_name!r} (choose with --sensor INDEX)", file=sys.stderr)
    attrs = {"scene_id": path.stem, "scene_file": str(path.resolve()), "sensor": sensor_name}
    t0 = time.perf_counter()
    if cfg.adaptive is not None:
        from lbf.datagen.adaptive import render_adaptive_cli, write_sample_map

        bufs = render_adaptive_cli(scene, cfg, max_depth, progress=cfg.progress).buffers
    else:
        bufs = render_buffers(scene, cfg.spp, cfg.seed, max_depth=max_depth, record_samples=cfg.samples,
                              sensor=cfg.sensor)
    bufs.attributes.update(attrs)
    t_noisy = time.perf_counter() - t0
    exr.write_buffers(cfg.out, bufs)  # also removes an old sidecar when --samples is off
    if cfg.sample_map:  # after the buffers: an interrupted render leaves no sampling map without its buffers
        write_sample_map(cfg.sample_map, bufs.spp_map, bufs.attributes.get("max_spp"))
    summary: dict[str, object] = {"out": cfg.out, "width": bufs.width, "height": bufs.height, "spp": cfg.spp,
                                  "max_depth": max_depth, "seconds": t_noisy}
    if cfg.ref_spp is not None:
        t0 = time.perf_counter()
        if cfg.workers > 1 or cfg.ray_address:  # passes as tasks (lbf.datagen.tasks); same pixels
            from lbf.datagen.tasks import render_user_reference

            ref = render_user_reference(path, cfg, max_depth, bufs.width, bufs.height)
        else:
            ref = render_reference(scene, cfg.ref_spp, cfg.seed + 1, max_depth=max_depth,
                                   pass_spp=cfg.ref_pass_spp, progress=cfg.progress, sensor=cfg.sensor)
        ref.attributes.update(attrs)
        exr.write_reference(cfg.ref_out, ref)
        summary.update(ref_out=cfg.ref_out, ref_spp=cfg.ref_spp, ref_seconds=time.perf_counter() - t0)
    return summary


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="lbf render",
        description="Render a Mitsuba 3 XML scene with the lbf_features path tracer into lbf noisy buffers "
                    "(all features: mean, variance of the mean, two half buffers; see docs/format.md), "
                    "optionally with a high-spp reference and per-sample records for RPF. The film is "
                    "forced to a box-filtered hdrfilm so pixel noise stays independent.",
        epilog="example: lbf render scene.xml --spp 8 --out scene_spp8.exr --ref-spp 4096 --ref-out ref.exr; "
               "adaptive: lbf render scene.xml --spp 8 --adaptive lbf --initial-spp 4 --out a.exr "
               "--sample-map a_spp.png")
    ap.add_argument("scene", help="Mitsuba 3 scene file (.xml)")
    add_config_arguments(ap, RenderConfig)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    cfg = config_from_args(RenderConfig, args)
    summary = render(args.scene, cfg)  # RenderInputError etc.: one line via lbf.errors.run_cli
    msg = (f"wrote {summary['out']} ({summary['width']}x{summary['height']}, {summary['spp']} spp, "
           f"max_depth {summary['max_depth']}, {summary['seconds']:.1f} s)")
    if "ref_out" in summary:
        msg += f" and {summary['ref_out']} ({summary['ref_spp']} spp, {summary['ref_seconds']:.1f} s)"
    print(msg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
