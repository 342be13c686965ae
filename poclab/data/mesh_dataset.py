"""A data set from your own files: a folder of meshes, or of SDF grids written by ``poclab sdf``, in the same format
as the procedural set, so that ``poclab train``, ``poclab evaluate`` and :class:`~poclab.data.dataset.ShapeDataset`
read it unchanged.

Conventions:

- Sources are the files under ``source`` with a mesh extension (``.obj .ply .stl .off .glb``) or ``.npz`` (an SDF
  file of :func:`poclab.geometry.sdf.save_sdf_npz`), found recursively and taken in sorted order of their path
  relative to ``source``. Hidden files and directories (a leading ``.``) are skipped.
- The **category** of a file is the first directory below ``source`` (``source/chair/a.obj`` is a chair); files
  directly in ``source`` have category :data:`FLAT_CATEGORY`. Names are lower-cased, and characters other than
  letters, digits, ``-`` and ``_`` become ``_``.
- A mesh is fitted into the cube like every mesh in poclab (:func:`~poclab.geometry.mesh_io.normalize_mesh`,
  margin 0.05) and its SDF sampled with ``sign`` (``winding`` for closed meshes, ``shell`` for open scans). An SDF
  file is taken as it is (it must already be ``resolution``^3, in cube coordinates), and its stored "mesh" is the
  marching-cubes surface of its zero level: the only surface it has.
- Splits are dealt exactly as in the procedural set: per category, the ``k``-th file (in sorted order) gets
  :func:`~poclab.data.dataset.shape_split` ``(seed, category, k, splits)``. A category with fewer than 20 files
  may get no val or test shape; ``splits=(1, 0, 0)`` puts everything in train. Adding or removing files of a
  category renumbers the files after them, and so may move those to another split: evaluate again after that.
- Shape ids are ``<category>-<k>`` (``k`` as six digits). Each shape file records the SHA-256 of its source, so a
  rerun keeps every file whose source is unchanged, rebuilds the rest, and resumes an interrupted build. Every
  write is atomic.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections import defaultdict
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from poclab.atomic import atomic_write
from poclab.data.dataset import (FORMAT_NAME, FORMAT_VERSION, INDEX_EVERY, INDEX_FILE, SHAPES_DIR, SPLITS,
                                 _check_splits, _claim, _stored_faces, _write_index, cache_root,
                                 holds_source_files, shape_split)
from poclab.errors import DatasetError, MeshError, SDFError
from poclab.geometry.grid import check_resolution
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.mesh_io import MESH_FORMATS, load_mesh, normalize_mesh
from poclab.geometry.sdf import SIGN_METHODS, load_sdf_npz, mesh_to_sdf

SDF_FORMAT = ".npz"
SOURCE_FORMATS = (*MESH_FORMATS, SDF_FORMAT)
FLAT_CATEGORY = "shape"  # the category of files directly in the source folder
SOURCE_KIND = "files"  # the index's ``source`` key; procedural sets have none


def find_sources(source: str | os.PathLike) -> list[tuple[Path, str]]:
    """(relative path, category) of every mesh or SDF file under ``source``, in sorted path order.

    Raises:
        DatasetError: ``source`` is not a directory or holds no such file.
    """
    root = Path(source)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a directory; give the folder that holds your meshes or SDF files")
    found = []
    for path in sorted(root.rglob("*")):
        relative = path.relative_to(root)
        if any(part.startswith(".") for part in relative.parts) or not path.is_file():
            continue
        if path.suffix.lower() in SOURCE_FORMATS:
            found.append((relative, category_name(relative.parts[0]) if len(relative.parts) > 1 else FLAT_CATEGORY))
    if not found:
        raise DatasetError(f"{root} holds no mesh or SDF file (looked for {', '.join(SOURCE_FORMATS)}, in "
                           "subfolders too); put your files there, one subfolder per category")
    return found


def category_name(folder: str) -> str:
    """A folder name as a category: lower case, anything but letters, digits, '-' and '_' replaced by '_'."""
    return re.sub(r"[^a-z0-9_-]", "_", folder.lower()) or "_"


def build_mesh_dataset(
    source: str | os.PathLike,
    out_dir: str | os.PathLike,
    resolution: int = 64,
    seed: int = 0,
    splits: Sequence[float] = (0.8, 0.1, 0.1),
    sign: str = "winding",
    progress: bool = True,
) -> Path:
    """Build (or resume, or update) in ``out_dir`` the data set of every mesh and SDF file under ``source``.

    Returns ``out_dir``. See the module docstring for categories, splits and what is stored.

    Raises:
        DatasetError: no source files; ``out_dir`` holds another data set or other files; a source file is not a
            readable mesh or SDF, or is an SDF of another resolution (the message names the file).
    """
    resolution = check_resolution(resolution)
    fractions = _check_splits(splits)
    if sign not in SIGN_METHODS:
        raise DatasetError(f"unknown SDF sign method {sign!r}; choose one of {', '.join(SIGN_METHODS)}")
    source = Path(source)
    sources = find_sources(source)
    categories = sorted({category for _, category in sources})
    settings = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "generator_version": None,
                "source": SOURCE_KIND, "sdf_sign": sign, "resolution": resolution, "seed": int(seed),
                "categories": categories, "splits": dict(zip(SPLITS, fractions))}
    root = Path(out_dir)
    if root.resolve() == source.resolve() or source.resolve() in root.resolve().parents:
        raise DatasetError(f"--out {root} is inside the source folder {source}; choose a directory outside it")
    # categories may grow with the folder: a new subfolder adds one without touching the others' shapes
    _claim(root, {key: value for key, value in settings.items() if key != "categories"})
    (root / SHAPES_DIR).mkdir(parents=True, exist_ok=True)
    for stale in [*root.glob(".*.tmp"), *(root / SHAPES_DIR).glob(".*.tmp")]:
        stale.unlink()  # left by a killed process
    _write_index(root, settings, len(sources), [], complete=False)

    rank: dict[str, int] = defaultdict(int)
    entries: list[dict] = []
    built = 0
    for relative, category in tqdm(sources, desc=f"files -> {resolution}^3", unit="file", disable=not progress):
        k = rank[category]
        rank[category] += 1
        sid = f"{category}-{k:06d}"
        entry = {"id": sid, "category": category, "split": shape_split(seed, category, k, fractions),
                 "file": f"{SHAPES_DIR}/{sid}.npz", "source": relative.as_posix()}
        meta = {"source": relative.as_posix(), "source_sha256": _sha256(source / relative), "resolution": resolution,
                "category": category, "sdf_sign": sign}
        n_faces = _stored_faces(root / entry["file"], meta)
        if n_faces is None:
            n_faces = _write_file_shape(source / relative, root / entry["file"], meta)
            built += 1
            if built % INDEX_EVERY == 0:
                _write_index(root, settings, len(sources), entries, complete=False)
        entries.append({**entry, "n_faces": n_faces})
    for orphan in set((root / SHAPES_DIR).glob("*.npz")) - {root / e["file"] for e in entries}:
        orphan.unlink()  # the shape of a source file that is gone
    _write_index(root, settings, len(sources), entries, complete=True)
    return root


def files_dataset_dir(source: str | os.PathLike, resolution: int) -> Path:
    """Where :func:`dataset_for` keeps the data set of a folder: ``<cache>/files-<name>-<hash of its path>-r<N>``."""
    source = Path(source).resolve()
    digest = hashlib.sha256(str(source).encode()).hexdigest()[:10]
    return cache_root() / f"files-{category_name(source.name)}-{digest}-r{check_resolution(resolution)}"


def dataset_for(path: str | os.PathLike, resolution: int, progress: bool = True) -> Path:
    """The data set directory to read for ``--data path``: ``path`` itself when it holds a data set (or nothing
    poclab can read, so that reading it raises the usual error), else the data set of the meshes and SDF files in
    it, built or brought up to date in :func:`files_dataset_dir` with the default splits, seed and sign."""
    path = Path(path)
    if (path / INDEX_FILE).is_file() or not holds_source_files(path):
        return path
    return build_mesh_dataset(path, files_dataset_dir(path, resolution), resolution=resolution, progress=progress)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_file_shape(path: Path, out: Path, meta: dict) -> int:
    """Turn one source file into a shape file at ``out``; its face count. DatasetError names a bad file."""
    resolution = meta["resolution"]
    try:
        if path.suffix.lower() == SDF_FORMAT:
            sdf, _ = load_sdf_npz(path)
            if sdf.shape[0] != resolution:
                raise DatasetError(f"{path}: an SDF of {sdf.shape[0]}^3, not {resolution}^3; recompute it with "
                                   f"`poclab sdf MESH -r {resolution}` or build the data set with -r {sdf.shape[0]}")
            mesh = sdf_to_mesh(sdf)  # the surface it has: its zero level, in cube coordinates
            variant = "sdf"
        else:
            mesh, _ = normalize_mesh(load_mesh(path))
            sdf = mesh_to_sdf(mesh, resolution, sign=meta["sdf_sign"]).astype(np.float32)
            variant = "mesh"
    except (MeshError, SDFError) as exc:
        raise DatasetError(f"{exc}; fix or remove that file and run the command again (built files are kept)") from None
    arrays = {"sdf": sdf.astype(np.float32), "vertices": np.asarray(mesh.vertices, np.float32),
              "faces": np.asarray(mesh.faces, np.int32), "category": np.array(meta["category"]),
              "variant": np.array(variant), "meta": np.array(json.dumps(meta, sort_keys=True))}
    atomic_write(out, lambda f: np.savez_compressed(f, **arrays))
    return len(mesh.faces)
