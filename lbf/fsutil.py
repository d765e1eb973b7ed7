"""File-system helpers: atomic writes (an interrupted run never leaves a partial file) and output-path checks.

Every command that writes a file runs :func:`check_outputs` before doing any
work: an output must not be one of the inputs under any alias (symlink, hard
link, ``..``), two outputs must not share a path, an existing file needs
``--force``, the extension must fit the format, and the folder must be writable.
Writes go to a temporary file beside the target and are renamed onto it; a full
disk becomes :class:`~lbf.errors.DiskFullError` naming the target, and the
temporary file is removed.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator, Sequence

from lbf.errors import DiskFullError, UsageError, is_disk_full

def is_temporary_of(name: str, target: str, suffix: str | None = None) -> bool:
    """True if file ``name`` is a temporary file that atomic_path(target, suffix) makes (and a crash leaves)."""
    t = Path(target)
    suf = suffix or "".join(t.suffixes) or ".tmp"
    return re.fullmatch(re.escape(f".{t.stem}.") + r"[a-z0-9_]{8}" + re.escape(suf), name) is not None


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """True if ``a`` and ``b`` name one file: the same inode when both exist, else the same resolved path."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def _nearest_existing(folder: Path) -> Path:
    folder = Path(os.path.abspath(folder))
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def check_writable_folder(folder: str | os.PathLike) -> None:
    """Raise UsageError naming ``folder`` (or its nearest existing parent) if a file cannot be created there.

    Probes by creating and removing a temporary file: permission bits alone do not
    tell (root, read-only mounts, ACLs).
    """
    base = _nearest_existing(Path(folder))
    if not base.is_dir():
        raise UsageError(f"{base}: is not a folder; cannot write {folder}")
    try:
        fd, probe = tempfile.mkstemp(prefix=".lbf-write-probe.", dir=base)
    except OSError as exc:
        if is_disk_full(exc):
            raise DiskFullError(base) from None
        raise UsageError(f"{base}: output folder is not writable ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)


def check_outputs(outputs: Sequence[tuple[str, str | os.PathLike, tuple[str, ...]]],
                  inputs: Sequence[str | os.PathLike], force: bool) -> None:
    """Refuse unsafe output paths before any work; raise UsageError naming the flag and path.

    ``outputs``: (flag, path, allowed suffixes such as ``(".exr",)``; empty: any) per file to write.
    ``inputs``: files the command reads. Refused: an output that is an input (any alias), two
    outputs on one path, an existing output without ``force``, a directory, a wrong suffix, an
    unwritable folder.
    """
    seen: list[tuple[str, Path]] = []
    for flag, raw, suffixes in outputs:
        path = Path(raw)
        if path.is_dir():
            raise UsageError(f"{flag} {path}: is a directory; give a file name")
        if suffixes and not path.name.lower().endswith(tuple(s.lower() for s in suffixes)):
            raise UsageError(f"{flag} {path}: must end in {' or '.join(suffixes)}")
        for inp in inputs:
            if same_file(path, inp):
                raise UsageError(f"{flag} {path}: is the input {inp}; choose another output path")
        for other_flag, other in seen:
            if same_file(path, other):
                raise UsageError(f"{other_flag} and {flag} name the same file {path}")
        seen.append((flag, path))
        if (path.exists() or path.is_symlink()) and not force:
            raise UsageError(f"{flag} {path}: exists; pass --force to overwrite it")
    for folder in dict.fromkeys(Path(raw).parent for _, raw, _ in outputs):
        check_writable_folder(folder)


def check_result_folder(flag: str, folder: str | os.PathLike) -> None:
    """A resumable result folder (datagen, evaluate): refuse a path that is an existing non-folder."""
    p = Path(folder)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{flag} {p}: exists and is not a folder; give a folder (new or to resume)")

from lbf.errors import LbfError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    The temporary name keeps ``path``'s extension (writers pick formats by it)
    unless ``suffix`` is given. On error the temporary file is removed.
    """
    path = Path(path)
    with _temporary(path, suffix) as tmp_path:
        try:
            yield tmp_path
        except OSError as exc:
            if is_disk_full(exc):
                raise DiskFullError(path) from None
            raise
        os.replace(tmp_path, path)


@contextlib.contextmanager
def atomic_paths(paths: Sequence[str | os.PathLike]) -> Iterator[list[Path]]:
    """Like atomic_path for several files written together: all temporaries first, then the renames.

    The renames happen in the order of ``paths`` once the whole block succeeded; on
    error no target changes. (Between two renames a reader may see the new first
    file with the old second one: files that belong together carry a shared digest.)
    """
    with contextlib.ExitStack() as stack:
        temps = [stack.enter_context(_temporary(p)) for p in paths]
        try:
            yield temps
        except OSError as exc:
            if is_disk_full(exc):
                name = getattr(exc, "filename", None)
                target = next((p for p, t in zip(paths, temps) if name and Path(name) == t), paths[0])
                raise DiskFullError(target) from None
            raise
        for p, t in zip(paths, temps):
            os.replace(t, p)


@contextlib.contextmanager
def _temporary(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """A temporary file beside ``path`` (its extension unless ``suffix``), removed on exit if still there."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=suffix or "".join(path.suffixes) or ".tmp",
                                   dir=path.parent)
    except OSError as exc:
        if is_disk_full(exc):
            raise DiskFullError(path) from None
        # name the file the user asked for, not our temporary (read-only folder, permissions)
        raise type(exc)(exc.errno, exc.strerror, str(path)) from None
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp makes the file 0600; give the result the mode a plain open() would have.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON via a temporary file and rename."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def hash_file(h: Any, path: str | os.PathLike) -> None:
    """Feed the bytes of file ``path`` to the hashlib object ``h``, a megabyte at a time."""
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


class FolderBusyError(LbfError):
    """Another process holds a result folder's lock."""


@contextlib.contextmanager
def folder_lock(root: str | os.PathLike, name: str, what: str) -> Iterator[None]:
    """Hold an exclusive lock on ``root/name`` (our pid inside) while a command writes ``root``.

    The lock is an ``flock``, so the kernel releases it when its process dies (a killed
    run never blocks the next one). ``what`` names the command in the message, e.g.
    ``'lbf train'``. Raises FolderBusyError while another process holds it.
    """
    import fcntl

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / name
    while True:
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise FolderBusyError(f"{root}: another {what} (pid {holder}) is writing this folder; "
                                  f"wait for it to finish") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder removed the file as we opened it: lock the new one
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)
