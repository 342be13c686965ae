"""Atomic file writes: the whole new file appears at once, or the old one (if any) stays as it was.

Every file poclab writes for a user (meshes, SDF files, data sets, checkpoints, reports, uploads) goes through
:func:`atomic_write` (internal caches, such as the latent cache and the tile bank, rename their files the same way): the bytes go to a temporary file beside the target (``.<name>.<random>.tmp``), are flushed to
disk, get the permissions a plain ``open`` would have given (``0o666`` less the umask; ``mkstemp`` alone makes them
private), and the file is then moved into place with ``os.replace``. A failure or an interrupt removes the
temporary file, so a reader never sees half a file and no partial file is left behind.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable


def _read_umask() -> int:
    mask = os.umask(0)  # the only portable way to read it is to set it, so it is read once, at import
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write(handle)`` on a temporary binary file beside ``path``, then move it to ``path``; returns the path.

    The directory must exist (an OSError says so otherwise).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
