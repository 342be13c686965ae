"""Atomic file writes: the whole new file appears at once, or the old one (if any) stays as it was.

Every file poclab writes for a user (meshes, SDF files, data sets, checkpoints, reports, uploads) goes through
:func:`atomic_write` (internal caches, such as the latent cache and the tile bank, rename their files the same
way): the bytes go to a temporary file beside the target (``.<name>.<random>.tmp``), are flushed to disk, get the
permissions a plain ``open`` would have given (``0o666`` less the umask; ``mkstemp`` alone makes them private),
and the file is then moved into place with ``os.replace``. A failure or an interrupt removes the temporary file,
so a reader never sees half a file and no partial file is left behind. An error of the file system (a missing
folder, a directory in the way, a full disk) names the target, not the temporary file.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable


def _read_umask() -> int:
    mask = os.umask(0)  # the only portable way to read it is to set it, so it is read once, at import
    os.umask(mask)
    return mask


_UMASK = _read_umask()
_TEMP_SUFFIX = ".tmp"  # a temporary file is ``.<name>.<random>`` + this (atomic_write, is_partial_write)


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write(handle)`` on a temporary binary file beside ``path``, then move it to ``path``; returns the path.

    The directory must exist (an OSError naming ``path`` says so otherwise).
    """
    path = Path(path)
    prefix = f".{path.name}."
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=_TEMP_SUFFIX)
    except OSError as exc:
        raise about_target(exc, path) from None
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        # only the file system's own errors about the temporary file, not those of a file ``write`` reads or of
        # a writer that raises OSError without an error number
        ours = exc.errno is not None and (exc.filename is None or Path(exc.filename).name.startswith(prefix))
        raise (about_target(exc, path) if ours else exc) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def is_partial_write(path: str | os.PathLike) -> bool:
    """Whether ``path`` is named as the temporary file of an :func:`atomic_write` (``.<name>.<random>.tmp``): one
    in progress in another process, or left by a process that was killed before it could remove it."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(_TEMP_SUFFIX) and name.count(".") >= 3


def check_writable(path: str | os.PathLike) -> Path:
    """Raise OSError naming ``path`` unless a file can be written there now.

    For commands that write their result after long work: the check runs before it, so a typo in an output path
    does not cost the work. As for every output file of poclab's commands, its folder must exist already (a
    mistyped folder is refused rather than made).
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a directory; give a file name in it", str(path))
    if not path.parent.exists():
        raise FileNotFoundError(errno.ENOENT, f"directory {path.parent} does not exist; create it first", str(path))
    if not path.parent.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "a part of the folder path is a file", str(path))
    try:
        with tempfile.TemporaryFile(dir=path.parent):  # can a new file be made there now?
            pass
    except OSError as exc:
        raise about_target(exc, path) from None
    return path


def about_target(exc: OSError, path: Path) -> OSError:
    """The same kind of error, naming the target ``path`` instead of a temporary file."""
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))

