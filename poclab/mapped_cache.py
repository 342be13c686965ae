"""New memory-mapped cache files whose disk space is reserved before anything is written.

Caches too large for memory (the tile bank, the ground-truth tiles) are written through a memory map. A store into
a mapped page that the disk has no room for raises no error: the process dies of SIGBUS ("Bus error"), hours into
a build. :func:`reserved_memmap` asks the file system for every block first (``posix_fallocate``), so a full disk
is a one-line ``OSError`` before the work. That needs Linux, or another system with ``posix_fallocate``, and a file
system that can reserve; elsewhere the file is made as ``np.lib.format.open_memmap`` makes it (sparse), and a full
disk is found only by the writes. Where a file system has no native reservation (NFSv3, some FUSE mounts), the C
library emulates it by writing one byte per block, which takes a pass over the file.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

import numpy as np

from poclab.atomic import about_target


def reserved_memmap(path: str | os.PathLike, dtype, shape: tuple[int, ...]) -> np.memmap:
    """A new .npy file at ``path`` of ``dtype`` and ``shape``, memory-mapped for writing, with its disk space
    reserved where the system can (the module docstring).

    Raises:
        OSError: naming ``path``: the disk has no room for the whole file (how much it needs and has free), or the
            file cannot be made there. A file it began is removed again.
    """
    path = Path(path)
    array = None
    try:
        array = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)  # sparse, of full size
        if hasattr(os, "posix_fallocate"):
            with open(path, "r+b") as handle:
                os.posix_fallocate(handle.fileno(), 0, os.fstat(handle.fileno()).st_size)
    except OSError as exc:
        if array is not None and exc.errno in (errno.EOPNOTSUPP, errno.EINVAL):
            return array  # a file system that cannot reserve: written as a plain memory map
        size = int(np.prod(shape)) * np.dtype(dtype).itemsize
        del array
        path.unlink(missing_ok=True)
        if exc.errno == errno.ENOSPC:
            free = shutil.disk_usage(path.parent).free
            raise OSError(errno.ENOSPC, f"no room on the disk: the cache needs {size / 2**30:.2f} GiB and "
                          f"{free / 2**30:.2f} GiB are free; free some space or choose another cache folder",
                          str(path)) from None
        raise about_target(exc, path) from None
    return array
