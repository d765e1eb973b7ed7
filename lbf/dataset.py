"""Dataset layout written by ``lbf datagen`` and read by training and evaluation.

::

    DATA/
      manifest.json                       # see Manifest below
      scenes/<scene_id>/spp0004.exr       # noisy buffers, one per spp level
      scenes/<scene_id>/spp0004.samples.npz   # optional per-sample records (RPF)
      scenes/<scene_id>/reference.exr     # high-spp reference

``manifest.json``::

    {"format": 1, "lbf_version": "...", "config": {...datagen config...},
     "versions": {"mitsuba": "...", "drjit": "...", "variant": "..."},
     "scenes": [{"id": "0003_glossy", "family": "glossy", "seed": 17,
                 "params": {...}, "spp": [4, 8], "ref_spp": 1024,
                 "timings": {"spp4": 0.8, "reference": 12.0},
                 "reference": {"spp": 1024, "rel_error_mean": 0.012, ...}}, ...]}

``reference`` (optional; absent in older manifests) describes the reference file:
the samples per pixel it reached and its per-pixel relative standard error
(lbf.stats.relative_std_error) as mean / p95 / max over pixels, with the target and
rounds of a reference rendered to an error target (``lbf datagen --ref-target-error``).

A scene entry lists only the spp levels that finished; the files are the truth
(a listed file that fails to read is reported by the reader that opens it).
"""
from __future__ import annotations

from lbf.errors import LbfError

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lbf.fsutil import write_json_atomic

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = 1
SCENES_DIR = "scenes"
REFERENCE_NAME = "reference.exr"


def buffer_filename(spp: int) -> str:
    return f"spp{int(spp):04d}.exr"


@dataclass
class SceneEntry:
    """One scene of a dataset: where its files are and how it was made."""

    id: str
    family: str
    seed: int
    params: dict[str, Any] = field(default_factory=dict)
    spp: list[int] = field(default_factory=list)
    ref_spp: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    root: Path = Path(".")
    #: How far the reference converged (module doc); {} when the manifest predates it.
    reference: dict[str, Any] = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        return self.root / SCENES_DIR / self.id

    def buffer_path(self, spp: int) -> Path:
        return self.folder / buffer_filename(spp)

    @property
    def reference_path(self) -> Path:
        return self.folder / REFERENCE_NAME

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "family": self.family, "seed": self.seed, "params": self.params,
                "spp": sorted(self.spp), "ref_spp": self.ref_spp, "timings": self.timings,
                **({"reference": self.reference} if self.reference else {})}


@dataclass
class Manifest:
    root: Path
    scenes: list[SceneEntry]
    config: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def scene(self, scene_id: str) -> SceneEntry:
        for s in self.scenes:
            if s.id == scene_id:
                return s
        raise KeyError(f"{self.root}: no scene {scene_id!r} in the manifest")

    def to_json(self) -> dict[str, Any]:
        from lbf import __version__

        out = dict(self.extra)
        out.update(format=MANIFEST_FORMAT, lbf_version=__version__, config=self.config, versions=self.versions,
                   scenes=[s.to_json() for s in self.scenes])
        return out


class DatasetError(LbfError, ValueError):
    """A dataset folder or manifest is missing or malformed."""


def load_manifest(root: str | os.PathLike) -> Manifest:
    """Read ``root/manifest.json``; DatasetError names the problem."""
    root = Path(root)
    path = root / MANIFEST_NAME
    if not path.exists():
        raise DatasetError(f"{root}: no {MANIFEST_NAME} (is this a folder made by 'lbf datagen'?)")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable manifest ({exc})") from None
    if data.get("format") != MANIFEST_FORMAT:
        raise DatasetError(f"{path}: manifest format {data.get('format')!r}, expected {MANIFEST_FORMAT}")
    scenes = []
    for i, s in enumerate(data.get("scenes", [])):
        try:
            scenes.append(SceneEntry(id=str(s["id"]), family=str(s["family"]), seed=int(s["seed"]),
                                     params=dict(s.get("params", {})), spp=[int(v) for v in s.get("spp", [])],
                                     ref_spp=int(s.get("ref_spp", 0)), timings=dict(s.get("timings", {})),
                                     root=root, reference=dict(s.get("reference", {}))))
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{path}: scene entry {i} malformed ({exc})") from None
    extra = {k: v for k, v in data.items() if k not in ("format", "lbf_version", "config", "versions", "scenes")}
    return Manifest(root, scenes, dict(data.get("config", {})), dict(data.get("versions", {})), extra)


def save_manifest(manifest: Manifest) -> None:
    """Write the manifest atomically (temporary file + rename)."""
    write_json_atomic(manifest.root / MANIFEST_NAME, manifest.to_json())
