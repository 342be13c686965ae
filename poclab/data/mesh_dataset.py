"""A data set from your own files: a folder of meshes, or of SDF grids written by ``poclab sdf``, in the same format
as the procedural set, so that ``poclab train``, ``poclab evaluate`` and :class:`~poclab.data.dataset.ShapeDataset`
read it unchanged.

Conventions:

- Sources are the files under ``source`` with a mesh extension (``.obj .ply .stl .off .glb``) or ``.npz`` (an SDF
  file of :func:`poclab.geometry.sdf.save_sdf_npz`), found recursively (through symbolic links) and taken in sorted
  order of their path relative to ``source``. Hidden files and folders (a leading ``.``) and folders holding a
  built data set are skipped.
- The **category** of a file is the first directory below ``source`` (``source/chair/a.obj`` is a chair); files
  directly in ``source`` have category :data:`FLAT_CATEGORY`. Names are lower-cased, and characters other than
  letters, digits, ``-`` and ``_`` become ``_``; two folders that come out the same are an error.
- A mesh is fitted into the cube like every mesh in poclab (:func:`~poclab.geometry.mesh_io.normalize_mesh`,
  margin 0.05) and its SDF sampled with ``sign`` (``winding`` for closed meshes, ``shell`` for open scans). An SDF
  file is taken as it is (it must already be ``resolution``^3, in cube coordinates), and its stored "mesh" is the
  marching-cubes surface of its zero level: the only surface it has.
- Splits are dealt exactly as in the procedural set: per category, the ``k``-th file (in sorted order) gets
  :func:`~poclab.data.dataset.shape_split` ``(seed, category, k, splits)``. A category with fewer than 20 files
  may get no val or test shape; ``splits=(1, 0, 0)`` puts everything in train. Adding or removing files of a
  category renumbers the files after them, and so may move those to another split: evaluate again after that.
- Shape ids are ``<category>-<k>`` (``k`` as six digits); a shape's file is named after its source's path, and
  records the SHA-256 of its contents, so a rerun keeps every shape whose source file is unchanged (even when other
  files were added), rebuilds the rest, removes those whose source is gone, and resumes an interrupted build.
  A mesh in which no grid sample is inside (open or flat, with ``sign="winding"``) is an error, not a shape.
  Every file to build is read before any is built, and one error names all that are unreadable.
- Every write is atomic, and one process at a time builds a directory. A first build shows its progress in an
  incomplete ``index.json``; an update of a complete set keeps the old (complete) index until it is done, so a
  set stays usable when an update fails or is interrupted (meanwhile the shape of a changed file may already be
  its new version). Either way a rerun resumes from the shape files written.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections import defaultdict
from pathlib import Path
from typing import Iterator, Sequence

try:
    import fcntl
except ImportError:  # not on Windows: builds there are not locked
    fcntl = None

import numpy as np
import trimesh
from tqdm.auto import tqdm

from poclab.data.dataset import (_UNREADABLE, FORMAT_NAME, FORMAT_VERSION, INDEX_EVERY, INDEX_FILE, LOCK_FILE,
                                 SHAPES_DIR, SOURCE_FORMATS,
                                 SPLITS, _check_splits, _claim, _stored_faces, _write_index, cache_root,
                                 holds_source_files, read_index, save_shape, shape_split)
from poclab.errors import DatasetError, MeshError, SDFError
from poclab.geometry.grid import check_resolution
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.mesh_io import load_mesh, normalize_mesh
from poclab.geometry.sdf import SIGN_METHODS, load_sdf_npz, mesh_to_sdf

SDF_FORMAT = ".npz"
FLAT_CATEGORY = "shape"  # the category of files directly in the source folder
SOURCE_KIND = "files"  # the index's ``source`` key; procedural sets have none


def find_sources(source: str | os.PathLike) -> list[tuple[Path, str]]:
    """(relative path, category) of every mesh or SDF file under ``source``, in sorted path order.

    Folders are followed through symbolic links (each real folder once); folders that hold a built data set
    (an ``index.json``) and hidden ones are skipped.

    Raises:
        DatasetError: ``source`` is not a directory, holds no such file, or two folders give the same category.
    """
    root = Path(source)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a directory; give the folder that holds your meshes or SDF files")
    found, seen = [], set()
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen or (Path(folder) / INDEX_FILE).is_file():
            subfolders[:] = []  # a symbolic-link loop, or a data set: not sources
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

    Returns ``out_dir``. See the module docstring for categories, splits and what is stored. Processes building
    the same directory at once (say, every rank of a ``torchrun``) take turns: the first builds, the others find
    it up to date.

    Raises:
        DatasetError: no source files; ``out_dir`` overlaps ``source``, or holds another data set or other files;
            a source file is not a readable mesh or SDF, has no inside, or is an SDF of another resolution (the
            message names the file).
    """
    resolution = check_resolution(resolution)
    fractions = _check_splits(splits)
    if sign not in SIGN_METHODS:
        raise DatasetError(f"unknown SDF sign method {sign!r}; choose one of {', '.join(SIGN_METHODS)}")
    source, root = Path(source), Path(out_dir)
    src, out = source.resolve(), root.resolve()
    if src == out or src in out.parents or out in src.parents:
        raise DatasetError(f"the data set directory {root} and the source folder {source} overlap; build the data "
                           "set outside the folder of your meshes (e.g. --out next to it)")
    sources = find_sources(source)
    categories = sorted({category for _, category in sources})
    settings = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "generator_version": None,
                "source": SOURCE_KIND, "sdf_sign": sign, "resolution": resolution, "seed": int(seed),
                "categories": categories, "splits": dict(zip(SPLITS, fractions))}
    # categories may grow with the folder: a new subfolder adds one without touching the others' shapes
    claimed = {key: value for key, value in settings.items() if key != "categories"}
    _claim(root, claimed)
    root.mkdir(parents=True, exist_ok=True)
    with _locked(root / LOCK_FILE):
        _claim(root, claimed)  # again: another process may have built it meanwhile
        jobs = _jobs(source, sources, resolution, seed, fractions, sign)
        if _up_to_date(root, settings, jobs):
            _remove_orphans(root, jobs)  # left if an update was killed after writing its index
            return root
        stored = [_stored_faces(root / entry["file"], meta) for entry, meta in jobs]
        # Every file to build is read before anything is written, so that all bad files are named at once and a
        # data set that was complete is left as it was.
        _check_sources([source / entry["source"] for (entry, _), n in zip(jobs, stored) if n is None], resolution)
        (root / SHAPES_DIR).mkdir(exist_ok=True)
        for stale in [*root.glob(".*.tmp"), *(root / SHAPES_DIR).glob(".*.tmp")]:
            stale.unlink()  # left by a killed process (we hold the lock: no one else is writing)
        # A complete index stays in place until the update is done: the set stays usable if the update fails
        # (a mesh with no inside is only found while building) or is killed, and a rerun resumes it from the
        # shape files. A first build (or an interrupted one) shows its progress in an incomplete index instead.
        updating = _is_complete(root)
        if not updating:
            _write_index(root, settings, len(jobs), [], complete=False)
        entries: list[dict] = []
        built = 0
        bar = tqdm(total=len(jobs), initial=len(jobs) - stored.count(None), desc=f"files -> {resolution}^3",
                   unit="file", disable=not progress)
        for (entry, meta), n_faces in zip(jobs, stored):
            if n_faces is None:
                n_faces = _write_file_shape(source / entry["source"], root / entry["file"], meta)
                built += 1
                bar.update()
                if built % INDEX_EVERY == 0 and not updating:
                    _write_index(root, settings, len(jobs), entries, complete=False)
            entries.append({**entry, "n_faces": n_faces})
        bar.close()
        # the new index first: until it is written, the old one may still list the shapes removed below
        _write_index(root, settings, len(jobs), entries, complete=True)
        _remove_orphans(root, jobs)
    return root


def _remove_orphans(root: Path, jobs) -> None:
    """Delete the shape files this module wrote whose source file is gone (not one of ``jobs``)."""
    kept = {root / entry["file"] for entry, _ in jobs}
    for orphan in (root / SHAPES_DIR).glob("*.npz"):
        if orphan not in kept and _is_ours(orphan):
            orphan.unlink()


def _is_complete(root: Path) -> bool:
    """Whether ``root`` holds the index of a complete data set (the settings are checked by ``_claim``)."""
    return (root / INDEX_FILE).is_file() and bool(read_index(root).get("complete"))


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


def _jobs(source: Path, sources, resolution: int, seed: int, fractions, sign: str) -> list[tuple[dict, dict]]:
    """(index entry without n_faces, shape meta) per source file, in order.

    The shape file is named after the source's path, not its rank, so that files added to a category reuse the
    shapes already built for the others (their rank, id and split may change; their file does not).
    """
    rank: dict[str, int] = defaultdict(int)
    jobs = []
    for relative, category in sources:
        k = rank[category]
        rank[category] += 1
        name = relative.as_posix()
        digest = _sha256(source / relative)
        entry = {"id": f"{category}-{k:06d}", "category": category, "split": shape_split(seed, category, k, fractions),
                 "file": f"{SHAPES_DIR}/{category}-{hashlib.sha256(name.encode()).hexdigest()[:16]}.npz",
                 "source": name, "source_sha256": digest}
        meta = {"source": name, "source_sha256": digest, "resolution": resolution, "category": category,
                "sdf_sign": sign}
        jobs.append((entry, meta))
    return jobs


def _up_to_date(root: Path, settings: dict, jobs) -> bool:
    """Whether ``root``'s index is complete and lists exactly these sources with these contents and settings."""
    if not (root / INDEX_FILE).is_file():
        return False
    index = read_index(root)
    if not index.get("complete") or any(index.get(k) != v for k, v in settings.items()):
        return False
    listed = [{k: e.get(k) for k in entry} for e, (entry, _) in zip(index["shapes"], jobs)]
    return len(index["shapes"]) == len(jobs) and listed == [entry for entry, _ in jobs] \
        and all((root / entry["file"]).is_file() for entry, _ in jobs)


def _is_ours(path: Path) -> bool:
    """Whether a .npz in ``shapes/`` is a shape file this module wrote (anything else there is left alone)."""
    if not re.fullmatch(r"[\w-]+-[0-9a-f]{16}\.npz", path.name):
        return False
    try:
        with np.load(path) as data:
            return "source_sha256" in json.loads(str(data["meta"]))
    except (*_UNREADABLE, json.JSONDecodeError):
        return False


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on ``path`` for a ``with`` block (``fcntl.flock``; no locking where fcntl is missing)."""
    with open(path, "a") as handle:
        if fcntl is not None:
            fcntl.flock(handle, fcntl.LOCK_EX)  # waits while another process builds; closing the file releases it
        yield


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


def _read_source(path: Path, resolution: int) -> tuple[np.ndarray | None, trimesh.Trimesh]:
    """(sdf, mesh) of one source file: an SDF file's (N, N, N) grid and the mesh of its zero level, or None and a
    mesh fitted into the cube. MeshError or SDFError for an unreadable file, DatasetError for another resolution."""
    if path.suffix.lower() == SDF_FORMAT:
        sdf, _ = load_sdf_npz(path)
        if sdf.shape[0] != resolution:
            raise DatasetError(f"{path}: an SDF of {sdf.shape[0]}^3, not {resolution}^3; recompute it with "
                               f"`poclab sdf MESH -r {resolution}`")
        return sdf, sdf_to_mesh(sdf)  # the surface it has: its zero level, in cube coordinates
    mesh, _ = normalize_mesh(load_mesh(path))
    return None, mesh


def _named(path: Path, exc: Exception) -> str:
    """The message of ``exc`` on one line, starting with ``path`` unless it names it already."""
    text = " ".join(str(exc).split())
    return text if str(path) in text else f"{path}: {text}"


def _write_file_shape(path: Path, out: Path, meta: dict) -> int:
    """Turn one source file into a shape file at ``out``; its face count. DatasetError names a bad file."""
    resolution = meta["resolution"]
    try:
        sdf, mesh = _read_source(path, resolution)
        variant = "sdf" if sdf is not None else "mesh"
        if sdf is None:
            sdf = mesh_to_sdf(mesh, resolution, sign=meta["sdf_sign"]).astype(np.float32)
            if not (sdf < 0).any():
                hint = "; an open or flat mesh needs --sign shell" if meta["sdf_sign"] == "winding" else ""
                raise DatasetError(f"{path}: no grid sample is inside it, so it has no shape at {resolution}^3{hint}")
    except (MeshError, SDFError) as exc:
        raise DatasetError(f"{_named(path, exc)}; fix or remove that file and run the command again (built files "
                           "are kept)") from None
    return save_shape(out, sdf, mesh, variant, meta)
