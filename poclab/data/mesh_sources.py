"""Which files of a source folder a mesh data set is made of: the sources, their categories, and the shard of each.

Sources are the files under the folder with a mesh extension or ``.npz``, found recursively, in sorted order of
their relative path; hidden entries and folders that hold a built data set (or a shard of one) are skipped. A
file's category is its first folder below the source (:data:`FLAT_CATEGORY` for files directly in it), and its
shard a stable hash of its relative path (:func:`shard_of`), so that adding files moves no other file to another
shard. See :mod:`poclab.data.mesh_dataset` for the rest of the conventions.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Sequence

try:
    import fcntl
except ImportError:  # not on Windows: builds there are not locked
    fcntl = None

import numpy as np

from poclab.data.dataset import _UNREADABLE, INDEX_FILE, SOURCE_FORMATS
from poclab.errors import DatasetError, MeshError, SDFError
from poclab.data.mesh_files import _named, _read_source

SHARD_INDEX = "shard.json"  # a shard directory's index, named apart so that no reader takes a shard for a data set


FLAT_CATEGORY = "shape"  # the category of files directly in the source folder


def find_sources(source: str | os.PathLike) -> list[tuple[Path, str]]:
    """(relative path, category) of every mesh or SDF file under ``source``, in sorted path order.

    Folders are followed through symbolic links (each real folder once); folders that hold a built data set
    (an ``index.json``) or a shard of one (``shard.json``) and hidden ones are skipped.

    Raises:
        DatasetError: ``source`` is not a directory, holds no such file, or two folders give the same category.
    """
    root = Path(source)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a directory; give the folder that holds your meshes or SDF files")
    found, seen = [], set()
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen or (Path(folder) / INDEX_FILE).is_file() or (Path(folder) / SHARD_INDEX).is_file():
            subfolders[:] = []  # a symbolic-link loop, or a data set or shard (its shape files): not sources
            continue
        seen.add(real)
        subfolders[:] = sorted(d for d in subfolders if not d.startswith("."))
        for name in files:
            path = Path(folder) / name
            if not name.startswith(".") and path.suffix.lower() in SOURCE_FORMATS:
                found.append(path.relative_to(root))
    if not found:
        raise DatasetError(f"{root} holds no mesh or SDF file (looked for {', '.join(SOURCE_FORMATS)}, in "
                           "subfolders too); put your files there, one subfolder per category")
    found.sort(key=lambda p: p.as_posix())
    folders: dict[str, str] = {}  # category -> the folder it came from
    out = []
    for relative in found:
        folder = relative.parts[0] if len(relative.parts) > 1 else "."
        category = category_name(folder) if folder != "." else FLAT_CATEGORY
        if folders.setdefault(category, folder) != folder:
            where = lambda f: "files directly in the folder" if f == "." else f"folder {f!r}"  # noqa: E731
            raise DatasetError(f"{where(folders[category])} and {where(folder)} both become category {category!r}; "
                               "rename one of them")
        out.append((relative, category))
    return out


def category_name(folder: str) -> str:
    """A folder name as a category: lower case, anything but letters, digits, '-' and '_' replaced by '_'."""
    return re.sub(r"[^\w-]", "_", folder.lower()) or "_"


def shard_of(name: str, count: int) -> int:
    """The shard (0 to ``count`` - 1) of the source file at relative POSIX path ``name``: the SHA-256 of the path
    modulo ``count``. It depends on nothing else, so adding files moves none of the others to another shard."""
    return int(hashlib.sha256(name.encode()).hexdigest(), 16) % count


def check_shard(shard) -> tuple[int, int] | None:
    """``shard`` as (i, n) with 0 <= i < n, or None for a whole build; DatasetError otherwise."""
    if shard is None:
        return None
    try:
        i, n = shard
        ok = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (i, n)) and 0 <= i < n
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise DatasetError(f"shard {shard!r} must be (i, n) with 0 <= i < n: shard i of n, counted from 0")
    return int(i), int(n)


def _check_sources(paths: Sequence[Path], resolution: int) -> None:
    """Read every source file in ``paths`` as the build will; one DatasetError naming every file that fails.

    Catches what reading shows (not a mesh, NaN vertices, an SDF file of another resolution); a mesh with no
    inside is found only once its SDF is computed.
    """
    bad = []
    for path in paths:
        try:
            _read_source(path, resolution)
        except (MeshError, SDFError, DatasetError) as exc:
            bad.append(_named(path, exc))
    if len(bad) == 1:
        raise DatasetError(f"{bad[0]}; fix or remove that file and run the command again (built files are kept)")
    if bad:
        listed = " ".join(f"({k}) {message}" for k, message in enumerate(bad, 1))
        raise DatasetError(f"{len(bad)} source files cannot be used (fix or remove them and run the command again; "
                           f"built files are kept): {listed}")


def _is_ours(path: Path) -> bool:
    """Whether a .npz in ``shapes/`` is a shape file this module wrote (anything else there is left alone)."""
    if not re.fullmatch(r"[\w-]+-[0-9a-f]{16}\.npz", path.name):
        return False
    try:
        with np.load(path) as data:
            return "source_sha256" in json.loads(str(data["meta"]))
    except (*_UNREADABLE, json.JSONDecodeError):
        return False
