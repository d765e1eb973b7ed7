"""OpenEXR I/O of the buffer format (see docs/format.md). The only module that reads or writes EXR.

Files:
- noisy buffers: ``{feature}.{stat}.{component}`` channels for every primary
  feature and statistic, header attributes ``lbf_kind='buffers'``, ``spp``,
  ``seed``, ``scene_id``, ``renderer``, ``lbf_version``; adaptively sampled buffers
  add a per-pixel ``spp`` channel (the header ``spp`` is then its mean);
- reference: ``color.mean.*`` and ``color.var.*``, ``lbf_kind='reference'``;
- RGB images (denoiser outputs): plain ``R``, ``G``, ``B``;
- per-sample records (optional, RPF): a sidecar ``<name>.samples.npz``; the EXR
  header's ``has_samples`` (0/1) and ``samples_digest`` tie the pair together.

Every reader validates and raises BufferError naming the file and channel.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import os
import struct
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from lbf import __version__
from lbf import channels as ch
from lbf.buffers import (ALL_STAT_KEYS, BufferError, PixelBuffers, Reference, SampleRecords, buffers_from_arrays, mean_spp,
                         validate_spp)
from lbf.errors import DiskFullError, is_disk_full, one_line
from lbf.fsutil import atomic_path, atomic_paths

KIND_BUFFERS = "buffers"
KIND_REFERENCE = "reference"
KIND_RGB = "rgb"
SAMPLES_SUFFIX = ".samples.npz"

# Header keys that OpenEXR owns; everything else is ours.
_EXR_STANDARD_KEYS = {"channels", "compression", "dataWindow", "displayWindow", "lineOrder",
                      "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type"}


def _openexr():
    import OpenEXR  # imported lazily: keeps `import lbf` light

    return OpenEXR


_INT32 = (-(2 ** 31), 2 ** 31 - 1)


def _header_value(v: Any) -> Any:
    """An OpenEXR header value: int (32-bit: larger ints are stored as decimal strings), float or str."""
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (int, np.integer)):
        return int(v) if _INT32[0] <= int(v) <= _INT32[1] else str(int(v))
    if isinstance(v, (float, np.floating)):
        return float(v)
    return str(v)


#: EXR compressions the writers accept (name -> OpenEXR constant). See docs/format.md, "Compression".
COMPRESSIONS: dict[str, str] = {"none": "NO_COMPRESSION", "rle": "RLE_COMPRESSION", "zips": "ZIPS_COMPRESSION",
                                "zip": "ZIP_COMPRESSION", "piz": "PIZ_COMPRESSION"}
#: What lbf writes unless told otherwise: uncompressed. Per-pixel statistics of a few noisy samples hardly
#: compress (ZIP saves ~8 %) and decoding ZIP dominated `lbf denoise`'s start-up; uncompressed files are
#: also read channel by channel (only what a method needs) without decoding the rest.
DEFAULT_COMPRESSION = "none"


def _compression(name: str) -> Any:
    if name not in COMPRESSIONS:
        raise ValueError(f"EXR compression {name!r}; expected one of {', '.join(COMPRESSIONS)}")
    return getattr(_openexr(), COMPRESSIONS[name])


def _write_exr(path: str | os.PathLike, planes: dict[str, np.ndarray], attributes: dict[str, Any],
               compression: str = DEFAULT_COMPRESSION) -> None:
    with atomic_path(path) as tmp:
        _write_exr_to(tmp, path, planes, attributes, compression)


def _write_exr_to(tmp: Path, target: str | os.PathLike, planes: dict[str, np.ndarray],
                  attributes: dict[str, Any], compression: str = DEFAULT_COMPRESSION) -> None:
    """Write the EXR to ``tmp``; errors name ``target`` (a full disk: DiskFullError)."""
    OpenEXR = _openexr()
    header = {"compression": _compression(compression), "type": OpenEXR.scanlineimage}
    for k, v in attributes.items():
        if k in _EXR_STANDARD_KEYS or v is None or k == "path":
            continue
        header[k] = _header_value(v)
    # Strided arrays are written as garbage by the bindings: always contiguous float32.
    channels = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in planes.items()}
    try:
        with _quiet_native_output():
            OpenEXR.File(header, channels).write(str(tmp))
    except RuntimeError as exc:  # the bindings report I/O errors as RuntimeError text
        if "no space left" in str(exc).lower() or "quota exceeded" in str(exc).lower():
            raise DiskFullError(target) from None
        raise BufferError(f"{target}: cannot write ({one_line(exc)})") from None


@contextlib.contextmanager
def _quiet_native_output():
    """Silence what the OpenEXR library prints (fds 1 and 2, and sys.stdout/stderr) while it runs.

    Its messages on truncated files duplicate ours; our errors name the file and the problem.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    saved = []
    for fd in (1, 2):
        with contextlib.suppress(OSError):
            saved.append((fd, os.dup(fd)))
    try:
        with open(os.devnull, "w") as sink:
            for fd, _ in saved:
                os.dup2(sink.fileno(), fd)
            try:  # the bindings also print through Python's sys.stdout
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    yield
            finally:
                _flush_c_stdio()
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


def _flush_c_stdio() -> None:
    """fflush(NULL): push out what C/C++ code buffered on stdout/stderr while they are redirected."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


_MAGIC = b"\x76\x2f\x31\x01"
#: EXR pixel types (chlist) -> numpy dtypes of the stored bytes (little endian).
_PIXEL_DTYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
#: Version-field flags the plain reader leaves to the library: tiled, deep data, multi-part.
_NOT_PLAIN_FLAGS = 0x200 | 0x800 | 0x1000
#: How much of a file's start is searched for the end of the header (ours take a few kB).
_HEADER_BYTES = 1 << 16
#: Scanlines are read in blocks of about this many bytes (bounded memory on top of the result).
_BLOCK_BYTES = 16 << 20


def _check_file(path: str | os.PathLike) -> Path:
    """``path`` as a Path, after checking it is a regular file starting with the OpenEXR magic number."""
    path = Path(path)
    if not path.exists():
        raise BufferError(f"{path}: no such file")
    if not path.is_file():
        raise BufferError(f"{path}: not a regular file")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != _MAGIC:
        raise BufferError(f"{path}: not an OpenEXR file")
    return path


def _truncated(path: Path, why: object) -> BufferError:
    return BufferError(f"{path}: unreadable or truncated OpenEXR file ({why})")


def _read_attrs(path: Path) -> tuple[dict[str, Any], list[str]]:
    """Our header attributes (plus ``path``) and the channel names, from the header alone (library)."""
    try:
        with _quiet_native_output():
            header = dict(_openexr().File(str(path), header_only=True).header())
    except (RuntimeError, ValueError, OSError) as exc:
        raise _truncated(path, exc) from None
    names = [c.name for c in header.get("channels", [])]
    attrs = {k: v for k, v in header.items() if k not in _EXR_STANDARD_KEYS}
    attrs["path"] = str(path)
    return attrs, names


@dataclass(frozen=True)
class _PlainLayout:
    """Where an uncompressed, single-part scanline EXR keeps its pixels.

    Such a file stores, after the header and a table of one 64-bit offset per scanline, one chunk
    per scanline: its y (int32), its byte count (int32), then each channel's ``width`` values in
    the header's channel order. That is enough to read any subset of channels with plain file
    reads; every other file (compressed, tiled, multi-part, sub-sampled) is left to libOpenEXR.
    """

    height: int
    width: int
    y0: int
    channels: dict[str, tuple[np.dtype, int]]  # name -> (stored dtype, byte offset in a scanline's data)
    row_bytes: int                            # bytes of one scanline's data, all channels
    first_chunk: int                          # file offset of scanline y0's chunk


def _cstring(buf: bytes, pos: int) -> tuple[str, int]:
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("latin-1"), end + 1


def _plain_layout(path: Path) -> _PlainLayout | None:
    """The layout of an uncompressed scanline file with contiguous chunks; None for anything else."""
    with open(path, "rb") as f:
        head = f.read(_HEADER_BYTES)
        try:
            (version,) = struct.unpack_from("<i", head, 4)
            if version & 0xFF != 2 or version & _NOT_PLAIN_FLAGS:
                return None
            pos, values = 8, {}
            while True:
                name, pos = _cstring(head, pos)
                if not name:
                    break
                _, pos = _cstring(head, pos)
                (size,) = struct.unpack_from("<i", head, pos)
                values[name] = head[pos + 4:pos + 4 + size]
                if pos + 4 + size > len(head):
                    return None
                pos += 4 + size
            if values.get("compression") != b"\0":
                return None
            x0, y0, x1, y1 = struct.unpack("<4i", values["dataWindow"])
            chlist, q, channels, offset = values["channels"], 0, {}, 0
            width, height = x1 - x0 + 1, y1 - y0 + 1
            while chlist[q:q + 1] != b"\0":
                cname, q = _cstring(chlist, q)
                ptype, _, xs, ys = struct.unpack_from("<iB3xii", chlist, q)
                q += 16
                if ptype not in _PIXEL_DTYPES or xs != 1 or ys != 1:
                    return None
                channels[cname] = (_PIXEL_DTYPES[ptype], offset)
                offset += _PIXEL_DTYPES[ptype].itemsize * width
        except (struct.error, ValueError, KeyError, IndexError):
            return None  # let the library word the problem
        if width <= 0 or height <= 0:
            return None
        f.seek(pos)
        table = np.fromfile(f, "<u8", count=height)
    if table.size != height:
        raise _truncated(path, "offset table cut short")
    stride = 8 + offset
    if height > 1 and not (np.diff(table.astype(np.int64)) == stride).all():
        return None  # chunks in another order: the library knows how
    if int(table[0]) + height * stride > path.stat().st_size:
        raise _truncated(path, f"{height} scanlines need {int(table[0]) + height * stride} bytes, "
                               f"the file has {path.stat().st_size}")
    return _PlainLayout(height, width, y0, channels, offset, int(table[0]))


def reads_in_part(path: str | os.PathLike) -> bool:
    """True when ``path`` is a file lbf reads channel by channel and row by row (uncompressed scanline)."""
    try:
        return _plain_layout(_check_file(path)) is not None
    except BufferError:
        return False


def _read_plain(path: Path, layout: _PlainLayout, groups: dict[str, list[str]],
                rows: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """Read channel groups straight into (H, W, C) float32 arrays, a block of scanlines at a time.

    ``rows``: only image rows [r0, r1) (0 = the first row of the data window).
    """
    r0, r1 = (0, layout.height) if rows is None else rows
    h, w = r1 - r0, layout.width
    out = {key: np.empty((h, w, len(names)), np.float32) for key, names in groups.items()}
    stride = 8 + layout.row_bytes
    # large reads in two halves of the rows on two threads: file reads and numpy's copies release the GIL, and
    # the kernel faults in each half's fresh output pages on its own thread
    parts = _read_threads if h * stride >= _THREADED_READ_BYTES else 1
    if parts == 1:
        _read_plain_rows(path, layout, groups, r0, 0, h, out)
        return out
    cuts = [h * i // parts for i in range(parts + 1)]
    with ThreadPoolExecutor(parts, thread_name_prefix="lbf-read") as pool:
        for job in [pool.submit(_read_plain_rows, path, layout, groups, r0, a, b, out)
                    for a, b in zip(cuts[:-1], cuts[1:])]:
            job.result()  # the first error (a truncated or corrupt chunk) is raised here
    return out


#: Reads of at least this many bytes are split over _read_threads threads (_read_plain).
_THREADED_READ_BYTES = 32 << 20
#: Threads of a large plain read: 2 (the reads are bound by memory, not by arithmetic), 1 on a one-core machine;
#: set_read_threads changes it (`lbf denoise --threads`).
_read_threads = min(2, os.cpu_count() or 1)


def set_read_threads(threads: int) -> None:
    """Read large uncompressed files on at most ``threads`` threads (>= 1; more than 2 is read as 2)."""
    global _read_threads
    if int(threads) < 1:
        raise ValueError(f"threads must be >= 1, got {threads!r}")
    _read_threads = min(2, int(threads))


def _read_plain_rows(path: Path, layout: _PlainLayout, groups: dict[str, list[str]], r0: int, a: int, b: int,
                     out: dict[str, np.ndarray]) -> None:
    """Rows [a, b) of _read_plain's output (image rows r0 + a .. r0 + b) into ``out``, a block of scanlines at a
    time, with its own file handle and block buffer."""
    w = layout.width
    stride = 8 + layout.row_bytes
    block_rows = max(1, min(b - a, _BLOCK_BYTES // stride))
    buf = np.empty((block_rows, stride), np.uint8)
    expect = np.arange(block_rows, dtype=np.int32)
    with open(path, "rb") as f:
        f.seek(layout.first_chunk + (r0 + a) * stride)
        for y in range(a, b, block_rows):
            n = min(block_rows, b - y)
            block = buf[:n]
            if f.readinto(memoryview(block).cast("B")) != n * stride:
                raise _truncated(path, f"scanline {layout.y0 + r0 + y} cut short")
            lead = block[:, :8].copy().view("<i4")
            if (lead[:, 0] != layout.y0 + r0 + y + expect[:n]).any() or (lead[:, 1] != layout.row_bytes).any():
                raise _truncated(path, f"corrupt scanline chunk near line {layout.y0 + r0 + y}")
            for key, names in groups.items():
                dst = out[key]
                for j, name in enumerate(names):
                    dtype, off = layout.channels[name]
                    dst[y:y + n, :, j] = block[:, 8 + off:8 + off + w * dtype.itemsize].view(dtype)


def _read_library(path: Path, groups: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """Read channel groups through libOpenEXR (compressed files, files written before lbf wrote them plain)."""
    try:
        with _quiet_native_output():
            exr = _openexr().File(str(path), separate_channels=True)
            planes = {name: np.asarray(c.pixels) for name, c in exr.channels().items()}
            del exr
    except (RuntimeError, ValueError, OSError) as exc:  # the bindings raise RuntimeError for truncated data
        raise _truncated(path, exc) from None
    wanted = {n for names in groups.values() for n in names}
    for name in [n for n in planes if n not in wanted]:
        del planes[name]
    out = {}
    for key, names in groups.items():
        arrs = []
        for n in names:
            if planes[n].dtype not in (np.float32, np.float16):
                raise BufferError(f"{path}: channel {n} has dtype {planes[n].dtype}, expected float32 or float16")
            arrs.append(planes.pop(n).astype(np.float32, copy=False))
        if len({a.shape for a in arrs}) != 1:
            raise BufferError(f"{path}: channels {', '.join(names)} differ in shape")
        out[key] = np.stack(arrs, axis=-1)  # planes are freed group by group: peak ~1x the data read
    return out


def _read_groups(path: str | os.PathLike, groups: dict[str, list[str]], kind: str | None = None,
                 nonfinite: dict[str, int] | None = None, require: dict[str, list[str]] | None = None,
                 rows: tuple[int, int] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read groups of channels of an EXR as ``{key: (H, W, len(names)) float32}`` and its attributes.

    Only the channels named are read (an uncompressed file: only their bytes). Groups whose channels
    are all present are returned; ``require`` (default: ``groups``) must be present or BufferError names
    every missing channel. ``kind``: the expected ``lbf_kind``. NaN/Inf raise BufferError unless a
    ``nonfinite`` dict is given: then they are replaced (see _replace_nonfinite) and counted per channel.
    ``rows``: only image rows [r0, r1) (cheap for uncompressed files; others are read whole and cut).
    """
    path = _check_file(path)
    attrs, present = _read_attrs(path)
    if kind is not None:
        _check_kind(attrs, kind, path)
    have = set(present)
    missing = [n for names in (groups if require is None else require).values() for n in names if n not in have]
    if missing:
        raise BufferError(f"{path}: missing channels {', '.join(missing)}")
    groups = {k: list(v) for k, v in groups.items() if all(n in have for n in v)}
    layout = _plain_layout(path)
    if layout is not None:
        for names in groups.values():
            for n in names:
                if layout.channels[n][0].kind == "u":
                    raise BufferError(f"{path}: channel {n} has dtype uint32, expected float32 or float16")
        if rows is not None and not 0 <= rows[0] < rows[1] <= layout.height:
            raise ValueError(f"{path}: rows {rows} outside the image's {layout.height}")
        arrays = _read_plain(path, layout, groups, rows)
    else:
        arrays = _read_library(path, groups)
        if rows is not None:
            arrays = {k: np.ascontiguousarray(a[rows[0]:rows[1]]) for k, a in arrays.items()}
    for key, names in groups.items():
        _check_finite(arrays[key], names, path, nonfinite)
    return arrays, attrs


def _check_finite(a: np.ndarray, names: list[str], path: Path, nonfinite: dict[str, int] | None) -> None:
    """NaN/Inf in (H, W, C) ``a`` (channels ``names``): BufferError, or replaced in place and counted."""
    if np.isfinite(a).all():
        return
    for j, n in enumerate(names):
        plane = a[..., j]
        if np.isfinite(plane).all():
            continue
        if nonfinite is None:
            bad = int(plane.size - np.count_nonzero(np.isfinite(plane)))
            raise BufferError(f"{path}: channel {n} holds {bad} NaN/Inf values")
        nonfinite[n] = nonfinite.get(n, 0) + _replace_nonfinite(plane)


def _replace_nonfinite(a: np.ndarray) -> int:
    """In place: NaN -> 0, +Inf/-Inf -> the largest/smallest finite value of ``a`` (0 if none); returns the count."""
    finite = np.isfinite(a)
    bad = int(a.size - np.count_nonzero(finite))
    if bad:
        lo, hi = (float(a[finite].min()), float(a[finite].max())) if bad < a.size else (0.0, 0.0)
        a[np.isnan(a)] = 0.0
        a[np.isposinf(a)] = hi
        a[np.isneginf(a)] = lo
    return bad


def _check_kind(attrs: dict[str, Any], kind: str, path: Path | str) -> None:
    found = attrs.get("lbf_kind")
    if found is not None and found != kind:
        raise BufferError(f"{path}: is an lbf {found!r} file, expected {kind!r}")


# ---------------------------------------------------------------- noisy buffers

def samples_path(path: str | os.PathLike) -> Path:
    """Sidecar path of the per-sample records of buffer file ``path``."""
    p = Path(path)
    return p.with_name(p.name[: -len(p.suffix)] + SAMPLES_SUFFIX if p.suffix else p.name + SAMPLES_SUFFIX)


def samples_digest(samples: SampleRecords) -> str:
    """16 hex digits of sha256 over the float32 per-sample data: the id shared by an EXR and its sidecar."""
    return hashlib.sha256(np.ascontiguousarray(samples.data, np.float32).data).hexdigest()[:16]


def write_buffers(path: str | os.PathLike, buffers: PixelBuffers, write_samples: bool = True,
                  compression: str = DEFAULT_COMPRESSION) -> None:
    """Write noisy buffers to ``path``, and their per-sample records (if any) to the sidecar.

    Both files go to temporaries first; the sidecar is renamed into place before the
    EXR, and the EXR's ``samples_digest`` must match the sidecar's, so a reader never
    uses records of another render. Without records, ``has_samples`` is 0 and an
    old sidecar at that path is removed (it belonged to the file this one replaces).
    ``compression``: one of COMPRESSIONS (default uncompressed, see docs/format.md).
    """
    if buffers.loaded is not None:
        raise BufferError(f"{path}: buffers read in part ({', '.join(sorted(buffers.loaded))}) cannot be written")
    planes = {}
    for feat, comps in ch.PRIMARY_FEATURES.items():
        for stat in ch.STATS:
            arr = buffers[feat].stat(stat)
            for i, name in enumerate(ch.feature_channels(feat, stat)):
                planes[name] = arr[..., i]
    if buffers.spp_map is not None:
        planes[ch.SPP_CHANNEL] = buffers.spp_map
    attrs = dict(buffers.attributes)
    attrs.pop("samples_digest", None)
    spp = buffers.spp if buffers.spp_map is not None else int(buffers.spp)
    attrs.update(lbf_kind=KIND_BUFFERS, spp=spp, lbf_version=__version__)
    with_samples = buffers.samples is not None and write_samples
    attrs["has_samples"] = int(with_samples)
    if not with_samples:
        _write_exr(path, planes, attrs, compression)
        samples_path(path).unlink(missing_ok=True)
        return
    digest = samples_digest(buffers.samples)
    attrs["samples_digest"] = digest
    side = samples_path(path)
    with atomic_paths([side, path]) as (tmp_side, tmp_exr):
        _write_samples_to(tmp_side, side, buffers.samples, digest)
        _write_exr_to(tmp_exr, path, planes, attrs, compression)


def read_buffers(path: str | os.PathLike, load_samples: bool = False,
                 stats: Iterable[str] | None = None, rows: tuple[int, int] | None = None) -> PixelBuffers:
    """Read and validate a noisy buffer file; with ``load_samples`` also its sidecar (required then).

    ``stats``: read only these ``"feature.stat"`` keys (channels.stat_key; ``color.mean`` is always
    read) and return buffers in part (PixelBuffers.loaded). Every channel must still be in the file;
    only the channels read are checked for NaN/Inf and negative variances. None: everything.
    ``rows``: only image rows [r0, r1) (a band of the image, as ``crop`` would cut it; adaptive buffers
    get the band's mean count as ``spp``); cheap for uncompressed files. No per-sample records then.
    """
    return _read_buffers(path, load_samples, None, stats, rows)


def read_buffers_sanitized(path: str | os.PathLike, load_samples: bool = False, stats: Iterable[str] | None = None,
                           rows: tuple[int, int] | None = None) -> tuple[PixelBuffers, dict[str, int]]:
    """Like read_buffers, but tolerate NaN/Inf: NaN -> 0, +/-Inf -> the channel's finite max/min.

    Returns (buffers, counts): counts maps each channel that held non-finite values
    (``'samples'`` for the per-sample sidecar) to how many were replaced; empty when clean.
    """
    counts: dict[str, int] = {}
    return _read_buffers(path, load_samples, counts, stats, rows), counts


def _read_buffers(path: str | os.PathLike, load_samples: bool, nonfinite: dict[str, int] | None,
                  stats: Iterable[str] | None = None, rows: tuple[int, int] | None = None) -> PixelBuffers:
    if rows is not None and load_samples:
        raise ValueError("per-sample records are read for the whole image only (rows=None)")
    loaded = None
    keys = list(ALL_STAT_KEYS)
    if stats is not None:
        loaded = frozenset(stats) | {ch.stat_key(ch.COLOR, ch.MEAN)}
        unknown = sorted(k for k in loaded if k not in ALL_STAT_KEYS)
        if unknown:
            raise ValueError(f"unknown buffer statistics {', '.join(unknown)}; known: {', '.join(ALL_STAT_KEYS)}")
        keys = [k for k in ALL_STAT_KEYS if k in loaded]
    groups = {k: ch.feature_channels(*k.split(".")) for k in keys}
    # every channel must be in the file whatever is read (a malformed file is refused by every method);
    # the per-pixel count channel is read whenever the file has one (adaptive renders)
    arrays, attrs = _read_groups(path, {**groups, ch.SPP_CHANNEL: [ch.SPP_CHANNEL]}, KIND_BUFFERS, nonfinite,
                                 require={k: ch.feature_channels(*k.split(".")) for k in ALL_STAT_KEYS}, rows=rows)
    if "spp" not in attrs:
        raise BufferError(f"{path}: header has no 'spp' attribute")
    spp_map = None
    if ch.SPP_CHANNEL in arrays:  # adaptively sampled: per-pixel counts, header spp = their mean
        if nonfinite:  # NaN/Inf in the count channel are never sanitized
            bad = nonfinite.pop(ch.SPP_CHANNEL, 0)
            if bad:
                raise BufferError(f"{path}: channel {ch.SPP_CHANNEL} holds {bad} NaN/Inf values")
        spp_map = arrays.pop(ch.SPP_CHANNEL)[..., 0]
        try:
            header_spp = float(attrs["spp"])
        except (TypeError, ValueError):
            raise BufferError(f"{path}: header spp {attrs['spp']!r} is not a number") from None
        spp = mean_spp(spp_map)
        whole = rows is None or (rows[0] == 0 and rows[1] >= read_image_size(path)[0])
        if whole and not np.isclose(header_spp, float(spp), rtol=1e-5, atol=0):  # EXR float attributes are 32-bit
            raise BufferError(f"{path}: header spp {header_spp:g} is not the mean {spp:g} of channel {ch.SPP_CHANNEL}")
    else:
        spp = validate_spp(attrs["spp"], str(path))
    for key in keys:
        feat, stat = key.split(".")
        if stat == ch.VAR and (arrays[key] < 0).any():
            raise BufferError(f"{path}: channel group {feat}.var has negative values")
    samples = None
    if load_samples:
        if str(attrs.get("has_samples", "1")) == "0":
            raise BufferError(f"{path}: no per-sample records (header has_samples=0; render with --samples "
                              "to record them)")
        if spp_map is not None and not (spp_map == spp_map.flat[0]).all():
            raise BufferError(f"{path}: per-sample records need the same sample count in every pixel")
        samples = read_samples_file(samples_path(path), expect_hw=arrays[ch.stat_key(ch.COLOR, ch.MEAN)].shape[:2],
                                    expect_spp=int(spp), nonfinite=nonfinite,
                                    expect_digest=attrs.get("samples_digest")).data
    try:
        return buffers_from_arrays(arrays, spp, attrs, samples, spp_map, loaded)
    except BufferError as exc:
        raise BufferError(f"{path}: {exc}") from None


def write_samples_file(path: str | os.PathLike, samples: SampleRecords) -> None:
    """Write per-sample records alone: compressed NPZ with ``data`` (H,W,S,C) float32, ``channels``, ``digest``."""
    with atomic_path(path, suffix=".npz") as tmp:
        _write_samples_to(tmp, path, samples, samples_digest(samples))


def _write_samples_to(tmp: Path, target: str | os.PathLike, samples: SampleRecords, digest: str) -> None:
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, data=np.ascontiguousarray(samples.data, np.float32),
                                channels=np.array(ch.SAMPLE_CHANNELS), digest=np.array(digest))
    except OSError as exc:
        if is_disk_full(exc):
            raise DiskFullError(target) from None
        raise


def read_samples_file(path: str | os.PathLike, expect_hw: tuple[int, int] | None = None,
                      expect_spp: int | None = None, nonfinite: dict[str, int] | None = None,
                      expect_digest: str | None = None) -> SampleRecords:
    """Read and validate a per-sample record sidecar (``nonfinite``: as in _gather, key ``'samples'``).

    ``expect_digest``: the ``samples_digest`` of the EXR it belongs to (None: files
    written before lbf recorded digests, not checked).
    """
    path = Path(path)
    if not path.exists():
        raise BufferError(f"{path}: no per-sample records (render with --samples to record them)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = z["data"]
            names = tuple(str(s) for s in z["channels"])
            digest = str(z["digest"]) if "digest" in z.files else None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise BufferError(f"{path}: unreadable per-sample records ({exc})") from None
    if expect_digest is not None and digest != str(expect_digest):
        raise BufferError(f"{path}: per-sample records belong to another render (digest {digest}, "
                          f"the EXR says {expect_digest}); re-render with --samples")
    if names != ch.SAMPLE_CHANNELS:
        missing = [n for n in ch.SAMPLE_CHANNELS if n not in names]
        raise BufferError(f"{path}: per-sample channels differ from the expected layout"
                          + (f"; missing {', '.join(missing)}" if missing else ""))
    if data.dtype != np.float32 or data.ndim != 4:
        raise BufferError(f"{path}: per-sample data has dtype {data.dtype} shape {data.shape}, expected float32 HxWxSxC")
    if expect_hw is not None and data.shape[:2] != tuple(expect_hw):
        raise BufferError(f"{path}: per-sample data is {data.shape[:2]}, image is {tuple(expect_hw)}")
    if expect_spp is not None and data.shape[2] != expect_spp:
        raise BufferError(f"{path}: per-sample data has {data.shape[2]} samples per pixel, header says {expect_spp}")
    if not np.isfinite(data).all():
        if nonfinite is None:
            raise BufferError(f"{path}: per-sample data holds {int((~np.isfinite(data)).sum())} NaN/Inf values")
        nonfinite["samples"] = nonfinite.get("samples", 0) + _replace_nonfinite(data)
    return SampleRecords(data)


# ---------------------------------------------------------------- references

def write_reference(path: str | os.PathLike, ref: Reference, compression: str = DEFAULT_COMPRESSION) -> None:
    planes = {}
    for stat, arr in ((ch.MEAN, ref.mean), (ch.VAR, ref.var)):
        for i, name in enumerate(ch.feature_channels(ch.COLOR, stat)):
            planes[name] = arr[..., i]
    attrs = dict(ref.attributes)
    attrs.update(lbf_kind=KIND_REFERENCE, spp=int(ref.spp), lbf_version=__version__)
    _write_exr(path, planes, attrs, compression)


def read_reference(path: str | os.PathLike) -> Reference:
    """Read and validate a reference file (colour mean and its variance)."""
    groups = {stat: ch.feature_channels(ch.COLOR, stat) for stat in (ch.MEAN, ch.VAR)}
    arrays, attrs = _read_groups(path, groups, KIND_REFERENCE)
    try:
        spp = int(attrs.get("spp", 0))
    except (TypeError, ValueError):
        raise BufferError(f"{path}: header spp {attrs.get('spp')!r} is not an integer") from None
    return Reference(arrays[ch.MEAN], arrays[ch.VAR], spp, attrs)


# ---------------------------------------------------------------- plain RGB

def write_rgb(path: str | os.PathLike, image: np.ndarray, attributes: dict[str, Any] | None = None,
              compression: str = DEFAULT_COMPRESSION) -> None:
    """Write an (H, W, 3) float32 image as an RGB EXR (temporary file + rename)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise BufferError(f"{path}: image has shape {image.shape}, expected HxWx3")
    attrs = dict(attributes or {})
    attrs.update(lbf_kind=KIND_RGB, lbf_version=__version__)
    _write_exr(path, {c: image[..., i] for i, c in enumerate(ch.RGB)}, attrs, compression)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an RGB EXR (channels R, G, B, or an lbf reference's colour mean) as (H, W, 3) float32."""
    rgb, mean = list(ch.RGB), ch.feature_channels(ch.COLOR, ch.MEAN)
    arrays, _ = _read_groups(path, {"rgb": rgb, "mean": mean}, require={})
    if "rgb" in arrays:
        return arrays["rgb"]
    if "mean" in arrays:
        return arrays["mean"]
    raise BufferError(f"{path}: missing channels {', '.join(mean)}")


def read_image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(height, width) of an EXR from its header alone (no pixel data is read)."""
    path = Path(path)
    if not path.is_file():
        raise BufferError(f"{path}: no such file")
    try:
        with _quiet_native_output():
            (x0, y0), (x1, y1) = _data_window(path)
    except (RuntimeError, ValueError, OSError) as exc:  # the bindings raise RuntimeError for bad headers
        raise BufferError(f"{path}: unreadable OpenEXR header ({exc})") from None
    return int(y1) - int(y0) + 1, int(x1) - int(x0) + 1


def _data_window(path: Path):
    return _openexr().File(str(path), header_only=True).header()["dataWindow"]


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """Our header attributes of an EXR file (plus ``path``), from the header alone."""
    return _read_attrs(_check_file(path))[0]
