"""Whole-or-nothing output for the whole library: write beside the target, then ``os.replace`` it into place.

Commands check their outputs before the work and report one that cannot be written in one line
(:func:`check_writable`, :func:`writing`, :class:`OutputError`: ``FOLDER: cannot write (reason)``)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary file path beside ``path``; on success it replaces ``path``, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` (an old one is removed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield tmp
        mask = _umask()
        os.chmod(tmp, 0o777 & ~mask)
        for f in tmp.rglob("*"):  # some writers (safetensors) create 0600 files: give them the usual mode
            if f.is_file() and not f.is_symlink():
                os.chmod(f, (f.stat().st_mode | 0o666) & 0o777 & ~mask)
        if path.exists():
            if not path.is_dir():
                raise FileExistsError(f"{path}: exists and is not a folder")
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
            os.replace(path, old / "x")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def checkpoint_dir(model_dir: str | os.PathLike) -> Path:
    """``MODEL.parent/.MODEL.checkpoint``: where a training into ``model_dir`` keeps its checkpoints until the
    model directory is written (every trainer uses this one name, so ``--resume`` finds them)."""
    model_dir = Path(model_dir)
    return model_dir.parent / f".{model_dir.name}.checkpoint"


# -- outputs that cannot be written ----------------------------------------------------------------------------


class OutputError(Exception):
    """An output that cannot be written: ``str(e)`` is ``FOLDER: cannot write (reason)``, ready for a command's
    one-line error (``folder`` and ``reason`` are attributes)."""

    def __init__(self, folder: str | os.PathLike, reason: str):
        self.folder, self.reason = Path(folder), reason
        super().__init__(f"{folder}: cannot write ({reason})")


def _output_folder(path: str | os.PathLike, folder: bool) -> Path:
    """The folder an output is written into: a file's parent; for a folder output, the folder itself."""
    path = Path(path)
    return path if folder else (path.parent if str(path.parent) else Path("."))


def _reason(e: OSError) -> str:
    return (e.strerror or str(e) or type(e).__name__).lower()  # "no space left on device", "read-only file system"


def check_writable(path: str | os.PathLike, folder: bool = False) -> Path:
    """Raise :class:`OutputError` unless the output ``path`` (a file; a folder when ``folder``) can be made: every
    existing ancestor is a folder, and the nearest one takes a new file (tried with a probe file, so a read-only
    file system or a folder without write permission is found before the work, not after it). Creates nothing
    that stays; returns ``Path(path)``. A full disk shows only while writing: see :func:`writing`."""
    path = Path(path)
    target = _output_folder(path, folder)
    if folder and path.exists() and not path.is_dir():
        raise OutputError(target, "it is a file, not a folder")
    probe = target.parent if folder else target  # a folder output is made beside itself, then moved in place
    existing = probe
    while not existing.exists():
        if existing.is_symlink():  # a dangling link
            raise OutputError(target, f"{existing} is a broken link")
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise OutputError(target, "it is a file, not a folder" if existing == target else f"{existing} is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".torchlip-probe.", dir=existing)
    except OSError as e:
        raise OutputError(target, _reason(e)) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)
    return path


def _within(name, folder: Path) -> bool:
    try:
        Path(os.path.abspath(os.fsdecode(name))).relative_to(os.path.abspath(folder))
        return True
    except ValueError:
        return False


@contextlib.contextmanager
def writing(path: str | os.PathLike, folder: bool = False):
    """Write the output ``path`` (a file; a folder when ``folder``) inside this block: it is checked first
    (:func:`check_writable`), and an ``OSError`` of writing it (no space left, a read-only file system, a file
    where a folder should be) becomes :class:`OutputError` naming its folder. OSErrors about files elsewhere
    (inputs, caches) and those a writer raised with a message of its own (no ``errno``) pass unchanged. The
    writers' atomic helpers (:func:`atomic_path`, :func:`atomic_dir`) have removed their temporary files by
    then, so nothing half-written remains::

        check_writable(out)            # before the work: a read-only or misnamed folder fails at once
        ...
        with writing(out):             # the write: a full disk is an OutputError too
            write_gltf(out, ...)"""
    check_writable(path, folder)
    target = _output_folder(path, folder)
    try:
        yield Path(path)
    except OutputError:
        raise
    except OSError as e:
        names = [n for n in (e.filename, getattr(e, "filename2", None)) if isinstance(n, (str, bytes, os.PathLike))]
        mine = target.parent if folder else target
        if e.errno is None or (names and not any(_within(n, mine) for n in names)):
            raise  # a writer's own message (no errno), or a file elsewhere
        raise OutputError(target, _reason(e)) from None
