"""``lbf train-selector``: train lbf-select's learned blend (lbf.filter.selector) for one LBF model.

The run folder (``--out``) is the unit of work: ``config.json``, ``cache/SHA/`` (per training image the model's
candidates at every scale, their SURE estimates and the reference: computed once, resumed when interrupted),
``metrics.json`` and ``selector.json``, the file ``lbf denoise --method lbf-select`` reads when it lies beside the
model as ``NAME.selector.json``. The loss is the mean over each step's images of log relMSE (ε = 0.01) of the
blended image, the log of what ``lbf evaluate``'s geometric means compare; the candidates are fixed, so a step
costs the small MLP only.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lbf.config import add_config_arguments, check_same_config, config_from_args, config_to_dict, save_config
from lbf.errors import LbfError, UsageError, require, run_cli

DESCRIPTION = """\
Train lbf-select's learned blend for one LBF model. lbf-select filters the image with
the network's θ and scaled copies (--scales) and blends them per pixel; the selector
is a small MLP that corrects the soft minimum of their SURE error estimates, trained
here on a dataset made by 'lbf datagen' against its references (loss: mean log
relMSE of the blended images). The network is not retrained.

The run folder (--out) is the unit of work: config.json, cache/ (each training
image's candidates, estimates and reference, computed once per model file; an
interrupted run resumes from it), metrics.json and selector.json. lbf-select uses a selector that
lies beside its model as NAME.selector.json (--install writes it there); the file
records the model's SHA-256 and is refused for any other model.
"""
CONFIG_NAME = "config.json"
SELECTOR_NAME = "selector.json"
#: fields that may change when a run folder is resumed (the rest must match its config.json)
RESUMABLE = ("threads", "progress", "install")


def _h(text: str, **extra) -> dict:
    return {"help": text, **extra}


@dataclass(frozen=True)
class SelectorTrainConfig:
    data: str = field(default="data/train", metadata=_h("dataset folder made by 'lbf datagen' (training scenes)"))
    out: str = field(default="runs/selector", metadata=_h("run folder (the unit of work; reruns resume it)"))
    model: str = field(default="", metadata=_h("the LBF model (ONNX) whose candidates are blended (default: the "
                                               "shipped lbf/models/default.onnx)"))
    val_data: str = field(default="", metadata=_h("optional dataset scored at the end (learned blend against the "
                                                  "soft minimum and the network's θ alone); not trained on"))
    exclude_families: tuple[str, ...] = field(default=(), metadata=_h("scene families of --data not to train on"))
    spp: tuple[int, ...] = field(default=(4, 8, 16, 32), metadata=_h("spp levels of each scene to train on"))
    scales: tuple[float, ...] = field(default=(1.0, 0.5, 2.0, 0.25, 4.0), metadata=_h(
        "candidate factors of the network's θ (the first must be 1, the network's own)"))
    hidden: tuple[int, ...] = field(default=(32, 32), metadata=_h("hidden layer sizes of the selector MLP"))
    steps: int = field(default=1200, metadata=_h("optimiser steps"))
    batch: int = field(default=32, metadata=_h("images per step (every pixel of each, --border cropped)"))
    lr: float = field(default=2e-3, metadata=_h("Adam learning rate"))
    border: int = field(default=8, metadata=_h("pixels cropped on every side before the loss (lbf evaluate's)"))
    seed: int = field(default=0, metadata=_h("seed of the initialisation and the batches"))
    install: bool = field(default=False, metadata=_h(
        "also write the selector beside the model as NAME.selector.json (replacing one there), where lbf-select "
        "finds it"))
    threads: int = field(default=0, metadata=_h("torch threads (0: torch's default)"))
    progress: bool = field(default=True, metadata=_h("show progress bars"))

    def validate(self) -> None:
        checks = [
            (bool(self.scales) and self.scales[0] == 1.0 and len(self.scales) >= 2 and all(s > 0 for s in self.scales),
             f"--scales {' '.join(map(str, self.scales))}: at least two, all > 0, the first 1"),
            (all(h >= 1 for h in self.hidden), f"--hidden {self.hidden}: sizes must be >= 1"),
            (self.steps >= 0 and self.batch >= 1 and self.lr > 0, "--steps >= 0, --batch >= 1 and --lr > 0"),
            (self.border >= 0 and self.threads >= 0, "--border and --threads must be >= 0"),
            (bool(self.spp), "--spp: at least one level"),
        ]
        for ok, msg in checks:
            if not ok:
                raise UsageError(msg)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lbf train-selector", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, SelectorTrainConfig)
    return p


def _model_path(cfg: SelectorTrainConfig) -> Path:
    from lbf.inference.method import default_model_path

    return Path(cfg.model) if cfg.model else default_model_path()


def _method(cfg: SelectorTrainConfig):
    from lbf.inference.method import SelectingLBFDenoiser

    return SelectingLBFDenoiser(model=_model_path(cfg), tile=0, selector="softmin", scales=cfg.scales)


def cached_images(data: str, out: Path, cfg: SelectorTrainConfig, exclude: tuple[str, ...] = ()) -> list[Path]:
    """Compute (or find) the cache file of every (scene, spp) of ``data``; returns their paths in order."""
    from tqdm import tqdm

    from lbf import exr
    from lbf.dataset import load_manifest
    from lbf.fsutil import atomic_path

    manifest = load_manifest(data)
    scenes = [s for s in manifest.scenes if s.family not in exclude]
    if not scenes:
        raise UsageError(f"{data}: no scenes left to use (families excluded: {', '.join(exclude) or 'none'})")
    out.mkdir(parents=True, exist_ok=True)
    method, paths = None, []
    for scene in tqdm(scenes, desc=f"candidates ({Path(data).name})", unit="scene", disable=not cfg.progress):
        ref = None
        for spp in cfg.spp:
            path = out / f"{scene.id}_{spp:04d}.npz"
            paths.append(path)
            if path.is_file():
                continue
            method = method or _method(cfg)
            ref = exr.read_reference(scene.reference_path).mean if ref is None else ref
            s = method.selection_inputs(exr.read_buffers(scene.buffer_path(spp), stats=method.reads))
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, outputs=s.outputs, errors=s.errors.astype(np.float32), inverse_weights=s.inverse_weights,
                             color_var=s.color_var, spp=np.asarray(s.spp, np.float32), reference=ref.astype(np.float32),
                             scene=scene.id, family=scene.family)
    return paths


def _image_tensors(path: Path, cfg: SelectorTrainConfig) -> dict:
    """One cached image as cropped pixel tensors: features (N, F), soft-min logits (N, K), candidates
    (N, K, 3), reference (N, 3)."""
    import torch

    from lbf.filter.selector import FEATURE_RADII, selector_features
    from lbf.filter.selection import DEFAULT_RADIUS, DEFAULT_TAU

    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    feats, base = selector_features(d["outputs"], d["errors"], d["inverse_weights"], d["color_var"], d["spp"],
                                    FEATURE_RADII, DEFAULT_RADIUS, DEFAULT_TAU)
    b = cfg.border
    crop = (slice(b, feats.shape[0] - b), slice(b, feats.shape[1] - b))
    k = base.shape[0]
    return {"x": torch.from_numpy(np.ascontiguousarray(feats[crop]).reshape(-1, feats.shape[-1])),
            "base": torch.from_numpy(np.ascontiguousarray(np.moveaxis(base[(slice(None),) + crop], 0, -1)).reshape(-1, k)),
            "cand": torch.from_numpy(np.ascontiguousarray(np.moveaxis(d["outputs"][(slice(None),) + crop], 0, -2))
                                     .reshape(-1, k, 3)),
            "ref": torch.from_numpy(np.ascontiguousarray(d["reference"][crop]).reshape(-1, 3)),
            "scene": str(d["scene"]), "family": str(d["family"]), "spp": int(round(float(np.mean(d["spp"]))))}


class _SelectorNet:
    """The selector's torch twin: logits = base_scale * soft-min logits + MLP(standardised features)."""

    def __init__(self, n_features: int, k: int, hidden: tuple[int, ...], mean, std):
        import torch

        sizes = (n_features, *hidden, k)
        layers = []
        for i in range(len(sizes) - 1):
            layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
            if i + 2 < len(sizes):
                layers.append(torch.nn.ReLU())
        self.mlp = torch.nn.Sequential(*layers)
        torch.nn.init.zeros_(layers[-1].weight)  # starts as the soft minimum
        torch.nn.init.zeros_(layers[-1].bias)
        self.base_scale = torch.nn.Parameter(torch.ones(()))
        self.mean, self.std = mean, std

    def parameters(self):
        return [*self.mlp.parameters(), self.base_scale]

    def weights(self, x, base):
        import torch

        return torch.softmax(self.base_scale * base + self.mlp((x - self.mean) / self.std), dim=1)

    def selector(self, cfg: SelectorTrainConfig, model_sha256: str, provenance: dict):
        from lbf.filter.selector import FEATURE_RADII, Selector
        from lbf.filter.selection import DEFAULT_RADIUS, DEFAULT_TAU

        linears = [m for m in self.mlp if hasattr(m, "weight")]
        return Selector(scales=tuple(cfg.scales), radii=FEATURE_RADII, soft_radius=DEFAULT_RADIUS, tau=DEFAULT_TAU,
                        mean=self.mean.numpy().astype(np.float32), std=self.std.numpy().astype(np.float32),
                        base_scale=float(self.base_scale.detach()),
                        layers=tuple((m.weight.detach().numpy().astype(np.float32),
                                      m.bias.detach().numpy().astype(np.float32)) for m in linears),
                        model_sha256=model_sha256, provenance=provenance)


def _relmse(weights, image: dict):
    out = (weights[..., None] * image["cand"]).sum(dim=1)
    return ((out - image["ref"]) ** 2 / (image["ref"] ** 2 + 0.01)).mean()


def _batch_loss(net: _SelectorNet, picked: list[dict]):
    """Mean over the images of log relMSE of their blends, all pixels in one MLP call."""
    import torch

    cat = {k: torch.cat([im[k] for im in picked]) for k in ("x", "base", "cand", "ref")}
    sizes = torch.tensor([len(im["ref"]) for im in picked])
    which = torch.repeat_interleave(torch.arange(len(picked)), sizes)
    out = (net.weights(cat["x"], cat["base"])[..., None] * cat["cand"]).sum(dim=1)
    err = ((out - cat["ref"]) ** 2 / (cat["ref"] ** 2 + 0.01)).mean(dim=1)
    per_image = torch.zeros(len(picked), dtype=err.dtype).index_add_(0, which, err) / sizes
    return torch.log(per_image).mean()


def score(net: _SelectorNet, images: list[dict]) -> dict:
    """Geometric means per spp of relMSE(learned) / relMSE(soft minimum) and / relMSE(the network's θ alone)."""
    import torch

    logs: dict[int, list[tuple[float, float]]] = {}
    with torch.no_grad():
        for im in images:
            learned = float(_relmse(net.weights(im["x"], im["base"]), im))
            soft = float(_relmse(torch.softmax(im["base"], dim=1), im))
            own = torch.zeros_like(im["base"])
            own[:, 0] = 1.0
            plain = float(_relmse(own, im))
            logs.setdefault(im["spp"], []).append((math.log(learned / soft), math.log(learned / plain)))
    return {str(spp): {"vs_softmin": math.exp(float(np.mean([a for a, _ in v]))),
                       "vs_network_theta": math.exp(float(np.mean([b for _, b in v]))), "images": len(v)}
            for spp, v in sorted(logs.items())}


def train_selector(cfg: SelectorTrainConfig) -> dict:
    """Run the whole stage in ``cfg.out``; returns the metrics written to metrics.json."""
    import torch
    from tqdm import tqdm

    from lbf.filter.selector import file_sha256, save_selector, selector_path_for
    from lbf.fsutil import write_json_atomic

    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / CONFIG_NAME
    if saved.is_file():
        check_same_config(json.loads(saved.read_text()), config_to_dict(cfg), RESUMABLE, str(saved))
    else:
        save_config(saved, cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    model_path = _model_path(cfg)
    model_sha = file_sha256(model_path)
    cache = out / "cache" / model_sha[:16]  # a changed model file (a new export) gets its own candidates
    train_paths = cached_images(cfg.data, cache / "train", cfg, tuple(cfg.exclude_families))
    images = [_image_tensors(p, cfg) for p in train_paths]
    x_all = torch.cat([im["x"] for im in images])
    net = _SelectorNet(x_all.shape[1], len(cfg.scales), tuple(cfg.hidden), x_all.mean(0), x_all.std(0) + 1e-6)
    del x_all
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    batch = min(cfg.batch, len(images))
    losses = []
    for _ in tqdm(range(cfg.steps), desc="selector", unit="step", disable=not cfg.progress):
        picked = [images[i] for i in rng.choice(len(images), batch, replace=False)]
        loss = _batch_loss(net, picked)
        if not torch.isfinite(loss):
            raise LbfError(f"selector training: non-finite loss at step {len(losses)} (check the cached images)")
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    metrics = {"steps": cfg.steps, "train_images": len(images),
               "train_loss_first_last_100": [float(np.mean(losses[:100])) if losses else None,
                                             float(np.mean(losses[-100:])) if losses else None],
               "train": score(net, images)}
    if cfg.val_data:
        val = [_image_tensors(p, cfg) for p in cached_images(cfg.val_data, cache / "val", cfg)]
        metrics["val"] = score(net, val)
    # the model as given (not this machine's absolute path: the file may ship)
    provenance = {"config": config_to_dict(cfg), "model": cfg.model or "the shipped lbf/models/default.onnx",
                  "train_images": len(images),
                  "train_metrics": metrics["train"]}
    selector = net.selector(cfg, model_sha, provenance)
    save_selector(out / SELECTOR_NAME, selector)
    if cfg.install:
        save_selector(selector_path_for(model_path), selector)
    write_json_atomic(out / "metrics.json", metrics)
    return metrics


def main(argv: list[str] | None = None) -> int:
    """Run ``lbf train-selector``; user errors propagate to lbf.errors.run_cli (one line, exit 2)."""
    args = build_parser().parse_args(argv)
    cfg = config_from_args(SelectorTrainConfig, args)
    require("torch", "lbf train-selector")
    metrics = train_selector(cfg)
    print(json.dumps({k: metrics[k] for k in ("train_images", "train", "val") if k in metrics}))
    from lbf.filter.selector import selector_path_for

    where = selector_path_for(_model_path(cfg)) if cfg.install else None
    print(f"selector: {Path(cfg.out) / SELECTOR_NAME}" + (f", installed as {where}" if where else
                                                           " (--install, or copy it beside the model as NAME.selector.json)"))
    return 0


if __name__ == "__main__":
    sys.exit(run_cli("lbf train-selector", main, None))
