"""``lbf denoise``: denoise one buffer file with LBF (onnxruntime, no torch) or any registered method."""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lbf import channels as ch
from lbf import exr
from lbf.buffers import BufferError, mean_spp
from lbf.errors import LbfError, UsageError
from lbf.fsutil import check_outputs
from lbf.inference.tiling import DEFAULT_TILE
from lbf.methods import DEFAULT_METHOD, METHODS, MODEL_METHODS, NO_KERNEL_METHODS, method_class, method_reads

PROG = "lbf denoise"
#: Methods that are tiled and take --tile.
TILED_METHODS = ("lbf", "lbf-select", "cbf")

DESCRIPTION = """\
Denoise a noisy lbf buffer file (an EXR with per-pixel feature statistics, as written
by `lbf render` / `lbf datagen`) and write the result as an RGB float32 EXR.

--method lbf-select (default) runs the learned filter: secondary features ->
network (onnxruntime, CPU) -> cross-bilateral filter with the network's θ and four
scaled copies (x0.25 .. x4, one pass) -> spike removal -> a per-pixel blend of the
five, weighted by a small learned selector from the filter's own error estimate
(SURE). --method lbf is the network's θ alone: about 1.5x faster at 720p, with
10-21 % more error on held-out scenes. The network is --model (its selector, if any, is the
NAME.selector.json beside it; without one lbf-select blends three copies by the
estimate's soft minimum), or the model shipped with the package. Large images are
processed in tiles (--tile) with a halo, so the result equals the untiled one and
memory stays bounded. Other methods: cbf
(the same filter with fixed parameters), the classical baselines nfor, rdfc, gem,
nlm, sure, lwr, rpf, amld (needs the 'amld' extra, scikit-image) and rhf (rpf and
rhf need the .samples.npz sidecar), oidn (Intel Open Image Denoise) and noisy (the
input colour unchanged).

Only the channels the method uses are read and checked for NaN/Inf (noisy: the
colour mean; oidn: colour, albedo and normal means; lbf, lbf-select and cbf: all
but the screen positions); every channel must be in the file.

Negative colour values (which no renderer of radiance produces) are accepted
with one warning on stderr; the methods treat them as they come (oidn clamps
them to 0).

Exit codes: 0 done, 2 bad input (missing/invalid file, missing channels, NaN/Inf
without --sanitize, model that does not match, output in the way: the input
itself under any alias, an existing file without --force, not .exr, a folder
that is not writable, a full disk); nothing is written on error and the output
appears atomically.
"""


class DenoiseOutputError(LbfError):
    """A method produced NaN/Inf output (inputs near the float32 limit, a broken model)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="IN.exr", help="noisy buffer file")
    p.add_argument("-o", "--out", metavar="OUT.exr", dest="out", default=None,
                   help="denoised RGB EXR to write (required)")
    p.add_argument("--output", dest="out", help=argparse.SUPPRESS)  # deprecated spelling of --out
    p.add_argument("--method", default=DEFAULT_METHOD, choices=list(METHODS),
                   help=f"denoiser (default: {DEFAULT_METHOD}; lbf: the network's θ alone, faster)")
    p.add_argument("--model", metavar="MODEL.onnx", default=None,
                   help="exported LBF network (default: the shipped lbf/models/default.onnx); --method lbf and "
                        "lbf-select only")
    p.add_argument("--tile", type=_tile_arg, default=None, metavar="N",
                   help="tile size in pixels for lbf/cbf (a halo is added around each), 0 = untiled, or auto "
                        f"(default): untiled up to {AUTO_UNTILED_MAX_PIXELS / 1e6:.1f} MP, which is faster (at 720p "
                        f"{AUTO_TILE}-px tiles' halos add ~10 %% to the work, 512-px ones ~40 %%), else {AUTO_TILE}, "
                        "which bounds the memory")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="threads for the numba kernels and the onnxruntime network, and at most this many (up "
                        "to 2) for reading a large uncompressed input (default: all cores; oidn always uses all "
                        "cores)")
    p.add_argument("--sanitize", action="store_true",
                   help="replace NaN by 0 and +/-Inf by the channel's largest/smallest finite value "
                        "(default: refuse inputs holding them)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary on stderr")
    return p


def _check_paths(inp: Path, out: Path, force: bool, extra_inputs: tuple[Path, ...] = ()) -> None:
    """Refuse a missing input and an unsafe output (see lbf.fsutil.check_outputs) before any work."""
    if not inp.exists():
        raise UsageError(f"{inp}: no such file")
    check_outputs([("--out", out, (".exr",))], [inp, *extra_inputs], force)


#: --tile auto: images up to this many pixels are denoised untiled (1280x720 at 8 spp: peak RSS 1.6 GB and
#: 1.39x faster than 512-px tiles, whose halos add ~40 % of pixels; docs/benchmarks.md), larger ones in
#: AUTO_TILE-px tiles (lbf.inference.tiling.DEFAULT_TILE), which bound the memory.
AUTO_UNTILED_MAX_PIXELS = 1 << 20
AUTO_TILE = DEFAULT_TILE


def _tile_arg(text: str) -> int | None:
    """--tile N (int >= 0) or "auto" (None)."""
    if text == "auto":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0 or 'auto', got {text!r}") from None


def auto_tile(height: int, width: int) -> int:
    """The tile size --tile auto picks for an image of height x width pixels (0 = untiled)."""
    return 0 if height * width <= AUTO_UNTILED_MAX_PIXELS else AUTO_TILE


def _method_options(name: str, args: argparse.Namespace) -> dict:
    if args.model is not None and name not in MODEL_METHODS:
        raise UsageError(f"--model applies to --method {' and '.join(MODEL_METHODS)} only, not {name!r}")
    if args.tile is not None and args.tile < 0:
        raise UsageError(f"--tile {args.tile}: must be >= 0")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads {args.threads}: must be >= 1")
    opts: dict = {}
    if name in TILED_METHODS:
        opts.update(tile=args.tile, progress=not args.quiet)
    if name in MODEL_METHODS:
        opts.update(model=args.model, threads=args.threads)
    return opts


def _limit_numba_threads(threads: int) -> None:
    """At most ``threads`` numba threads (never more than numba's pool holds)."""
    import numba

    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


def _nonfinite_summary(counts: dict[str, int]) -> str:
    total = sum(counts.values())
    shown = ", ".join(f"{k} ({v})" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])[:6])
    more = f" and {len(counts) - 6} more" if len(counts) > 6 else ""
    return f"{total} NaN/Inf values in {len(counts)} channel(s): {shown}{more}"


def run(args: argparse.Namespace) -> str:
    """Do the work; returns the summary line. Raises UsageError/BufferError/ModelError on bad input."""
    inp, out = Path(args.input), Path(args.out)
    cls = method_class(args.method)
    extra = (exr.samples_path(inp),) if cls.needs_samples else ()
    if args.model is not None:
        extra += (Path(args.model),)
    _check_paths(inp, out, args.force, extra)
    if args.tile is None and args.method in TILED_METHODS:
        args.tile = auto_tile(*exr.read_image_size(inp))
    options = _method_options(args.method, args)
    t0 = time.perf_counter()
    if args.threads is not None:
        exr.set_read_threads(args.threads)
        if args.method not in NO_KERNEL_METHODS:
            _limit_numba_threads(args.threads)
    method = cls(**options)  # load and validate the model before reading a large input
    if args.method == "lbf-select" and getattr(method, "selector", None) is None and not args.quiet:
        print(f"{PROG}: note: no selector beside {method.model.path} (NAME.selector.json): lbf-select blends three "
              "scaled θ by the soft minimum of their estimates; `lbf train-selector --model MODEL --install` "
              "trains the learned blend for it", file=sys.stderr)
    tm = time.perf_counter()
    reads = method_reads(method)  # the instance: a model's pipeline may read more (the screen positions)
    bands = _band_rows(cls, args, inp, method)
    if bands:  # a large uncompressed file: checked band by band, then denoised reading one band at a time
        info, counts = _scan_bands(inp, reads, bands)
        buffers = None
        if counts and args.sanitize:  # the replacement values need whole channels: read it whole after all
            bands = 0
    if not bands:
        buffers, counts = exr.read_buffers_sanitized(inp, load_samples=bool(cls.needs_samples), stats=reads)
        info = _InputInfo.of(buffers)
    if counts and not args.sanitize:
        raise UsageError(f"{inp}: {_nonfinite_summary(counts)}; pass --sanitize to replace them")
    notes = [f"sanitized {_nonfinite_summary(counts)}"] if counts else []
    if info.negative:
        print(f"{PROG}: warning: {inp}: {info.negative} colour values are negative (min {info.color_min:.3g}); "
              "radiance should be >= 0, results may be off", file=sys.stderr)
    t1 = time.perf_counter()
    if bands:
        image = method.denoise_rows(info.height, info.width, lambda y0, y1: exr.read_buffers(inp, stats=reads,
                                                                                             rows=(y0, y1)))
    else:
        image = method.denoise(buffers)
        del buffers  # the input is not needed any more: free it before the output is checked and encoded
    t2 = time.perf_counter()
    bad = int(image.size - np.count_nonzero(np.isfinite(image)))
    if bad:
        raise DenoiseOutputError(f"{inp}: method {args.method} produced {bad} NaN/Inf output values "
                                 f"(input colour up to {info.color_absmax:.3g}); nothing written")
    attrs = {"lbf_method": args.method, "source": inp.name, "spp": info.spp}
    if args.method in MODEL_METHODS:
        attrs["lbf_model"] = Path(method.model.path).name
        attrs["lbf_model_train_sha256"] = method.model.info.train_config_sha256
    exr.write_rgb(out, image, attrs)
    t3 = time.perf_counter()
    return "; ".join([f"{inp} ({info.width}x{info.height}, {info.spp} spp) -> {out} with {args.method}: "
                      f"setup {tm - t0:.2f} s, read {t1 - tm:.2f} s, denoise {t2 - t1:.2f} s, write {t3 - t2:.2f} s"]
                     + (["read in bands"] if bands else []) + notes)


@dataclass(frozen=True)
class _InputInfo:
    """What the command reports about its input: size, spp, and the colour's range."""

    height: int
    width: int
    spp: int | float
    negative: int
    color_min: float
    color_absmax: float

    @staticmethod
    def of(buffers: Any) -> "_InputInfo":
        c = buffers.color
        return _InputInfo(buffers.height, buffers.width, buffers.spp, int(np.count_nonzero(c < 0)),
                          float(c.min()), float(np.abs(c).max()))


#: Images of at least this many pixels are denoised reading one band of rows at a time (tiled methods,
#: uncompressed files): the input then never sits in memory whole (4K: 2 GB of statistics).
BANDED_MIN_PIXELS = 1 << 22


def _band_rows(cls: type, args: argparse.Namespace, inp: Path, method: Any) -> int:
    """Rows per band for the banded read (0: read the file whole)."""
    if args.method not in TILED_METHODS or args.tile <= 0 or cls.needs_samples or not exr.reads_in_part(inp):
        return 0
    h, w = exr.read_image_size(inp)
    return 256 if h * w >= BANDED_MIN_PIXELS and h > method.tile else 0


def _scan_bands(inp: Path, reads: tuple[str, ...] | None, band: int) -> tuple[_InputInfo, dict[str, int]]:
    """Read and check the whole file a band at a time, keeping only counts: (info, NaN/Inf per channel)."""
    h, w = exr.read_image_size(inp)
    counts: dict[str, int] = {}
    negative, cmin, cabs, spp_sum, spp = 0, np.inf, 0.0, 0.0, None
    for y0 in range(0, h, band):
        b, c = exr.read_buffers_sanitized(inp, stats=reads, rows=(y0, min(h, y0 + band)))
        for k, v in c.items():
            counts[k] = counts.get(k, 0) + v
        col = b.color
        negative += int(np.count_nonzero(col < 0))
        cmin, cabs = min(cmin, float(col.min())), max(cabs, float(np.abs(col).max()))
        if b.spp_map is not None:
            spp_sum += float(np.asarray(b.spp_map, np.float64).sum())
        else:
            spp = b.spp
    if spp is None:  # adaptive: the mean count of the whole image, as the header must say
        spp = mean_spp(np.array([spp_sum / (h * w)]))
        header = exr.read_header(inp)["spp"]
        if not np.isclose(float(header), float(spp), rtol=1e-5, atol=0):
            raise BufferError(f"{inp}: header spp {float(header):g} is not the mean {spp:g} of channel {ch.SPP_CHANNEL}")
    return _InputInfo(h, w, spp, negative, cmin, cabs), counts


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.out is None:
        parser.error("the following arguments are required: -o/--out")
    summary = run(args)  # UsageError, BufferError, ModelError, OSError: one line via lbf.errors.run_cli
    if not args.quiet:
        print(summary, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
