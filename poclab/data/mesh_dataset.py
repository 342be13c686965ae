"""A data set from your own files: a folder of meshes, or of SDF grids written by ``poclab sdf``, in the same format
as the procedural set, so that ``poclab train``, ``poclab evaluate`` and :class:`~poclab.data.dataset.ShapeDataset`
read it unchanged.

Conventions:

- Sources are the files under ``source`` with a mesh extension (``.obj .ply .stl .off .glb``) or ``.npz`` (an SDF
  file of :func:`poclab.geometry.sdf.save_sdf_npz`), found recursively (through symbolic links) and taken in sorted
  order of their path relative to ``source``. Hidden files and folders (a leading ``.``) and folders holding a
  built data set (or a shard of one) are skipped.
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
  Every file to build is read before any is built, and one error names all that are unreadable; or, with
  ``skip_failures`` (``poclab dataset meshes``), a file that cannot be made a shape is listed with its reason in
  ``failures.json`` and left out (its rank stays taken, so no other shape's id or split depends on failures).
- ``workers`` processes build files at once, and a build can be cut into shards by a hash of each file's path
  (:func:`shard_of`), each built anywhere and joined by :func:`poclab.data.shards.merge_shards`; shape files are
  written reproducibly (fixed zip timestamps), so every way of building gives the same bytes.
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
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Iterator, Sequence

try:
    import fcntl
except ImportError:  # not on Windows: builds there are not locked
    fcntl = None

import numpy as np
from tqdm.auto import tqdm

from poclab.atomic import atomic_write
from poclab.data.dataset import (FORMAT_NAME, FORMAT_VERSION, INDEX_EVERY, INDEX_FILE, LOCK_FILE,
                                 SHAPES_DIR, SPLITS, _check_splits, _claim, _index_problem,
                                 _stored_faces, _write_index, cache_root, holds_source_files, read_index,
                                 shape_split)
from poclab.errors import DatasetError
from poclab.geometry.grid import check_resolution
from poclab.geometry.sdf import SIGN_METHODS
# FLAT_CATEGORY, SHARD_INDEX, category_name, shard_of, FAILURES_FILE, read_failures, save_file_shape and SDF_FORMAT
# are public here too
from poclab.data.mesh_sources import (  # noqa: F401
    FLAT_CATEGORY, SHARD_INDEX, _check_sources, _is_ours, category_name, check_shard, find_sources, shard_of,
)
from poclab.data.mesh_files import (  # noqa: F401
    _FAILURE_KEYS, FAILURES_FILE, SDF_FORMAT, _build_task, _read_failures, _sha256,
    _watch_parent, _worker_context, _write_failures, read_failures, save_file_shape,
)

SOURCE_KIND = "files"  # the index's ``source`` key; procedural sets have none


def file_settings(resolution: int, seed: int, fractions: Sequence[float], sign: str, categories: Sequence[str]) -> dict:
    """The settings block of a data set built from files, keys in the order every index of one lists them (so
    that a merge of shards writes the same ``index.json``, byte for byte, as a one-machine build)."""
    return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "generator_version": None,
            "source": SOURCE_KIND, "sdf_sign": sign, "resolution": int(resolution), "seed": int(seed),
            "categories": list(categories), "splits": dict(zip(SPLITS, (float(f) for f in fractions)))}


def build_mesh_dataset(
    source: str | os.PathLike,
    out_dir: str | os.PathLike,
    resolution: int = 64,
    seed: int = 0,
    splits: Sequence[float] = (0.8, 0.1, 0.1),
    sign: str = "winding",
    progress: bool = True,
    workers: int = 1,
    shard: tuple[int, int] | None = None,
    skip_failures: bool = False,
) -> Path:
    """Build (or resume, or update) in ``out_dir`` the data set of every mesh and SDF file under ``source``.

    Returns ``out_dir``. See the module docstring for categories, splits and what is stored. Processes building
    the same directory at once (say, every rank of a ``torchrun``) take turns: the first builds, the others find
    it up to date.

    ``workers`` > 1 builds that many files at once in separate processes; the files are the same for any number.
    ``shard=(i, n)`` builds only the files of shard ``i`` of ``n`` (:func:`shard_of`) into a shard directory
    (``shard.json`` instead of ``index.json``, see :mod:`poclab.data.shards`), for
    :func:`~poclab.data.shards.merge_shards` to join. ``skip_failures`` lists a file that cannot be made a shape
    in ``out_dir/failures.json`` (:data:`FAILURES_FILE`) and goes on without it, instead of raising.

    Raises:
        DatasetError: no source files; ``out_dir`` overlaps ``source``, or holds another data set, another shard or
            other files; and, unless ``skip_failures``, a source file is not a readable mesh or SDF, has no inside,
            or is an SDF of another resolution (the message names the file).
    """
    resolution = check_resolution(resolution)
    fractions = _check_splits(splits)
    workers = _check_workers(workers)
    shard = check_shard(shard)
    if sign not in SIGN_METHODS:
        raise DatasetError(f"unknown SDF sign method {sign!r}; choose one of {', '.join(SIGN_METHODS)}")
    source, root = Path(source), Path(out_dir)
    src, out = source.resolve(), root.resolve()
    if src == out or src in out.parents or out in src.parents:
        raise DatasetError(f"the data set directory {root} and the source folder {source} overlap; build the data "
                           "set outside the folder of your meshes (e.g. --out next to it)")
    if workers > 1:
        _worker_context()  # the fork server imports poclab while this process reads the folder
    sources = find_sources(source)
    settings = file_settings(resolution, seed, fractions, sign, sorted({category for _, category in sources}))
    index_name = INDEX_FILE
    if shard is not None:
        index_name = SHARD_INDEX
        names = "\n".join(relative.as_posix() for relative, _ in sources)
        # which shard this is, then (unclaimed, like the categories) the whole file list it is a part of
        settings = {**settings, "shard": {"index": shard[0], "count": shard[1]}, "sources": len(sources),
                    "sources_sha256": hashlib.sha256(names.encode()).hexdigest()}
    # the file list may grow with the folder: a new subfolder adds a category without touching the others' shapes
    claimed = {key: value for key, value in settings.items() if key not in _UNCLAIMED}
    _claim_dir(root, claimed, index_name)
    root.mkdir(parents=True, exist_ok=True)
    with _locked(root / LOCK_FILE):
        _claim_dir(root, claimed, index_name)  # again: another process may have built it meanwhile
        jobs = _jobs(source, sources, resolution, seed, fractions, sign, shard)
        # A file that failed before with these very contents fails again: it is reported, not retried (delete
        # failures.json to retry them all), so a rerun of an unchanged folder does nothing.
        recorded = {(f["source"], f["source_sha256"]): f for f in _read_failures(root)} if skip_failures else {}
        known = [recorded[entry["source"], entry["source_sha256"]] for entry, _ in jobs
                 if (entry["source"], entry["source_sha256"]) in recorded]
        jobs = [(entry, meta) for entry, meta in jobs if (entry["source"], entry["source_sha256"]) not in recorded]
        if _up_to_date(root, index_name, settings, jobs, known):
            _remove_orphans(root, jobs)  # left if an update was killed after writing its index
            return root
        stored = [_stored_faces(root / entry["file"], meta) for entry, meta in jobs]
        if not skip_failures:
            # Every file to build is read before anything is written, so that all bad files are named at once and
            # a data set that was complete is left as it was.
            _check_sources([source / entry["source"] for (entry, _), n in zip(jobs, stored) if n is None],
                           resolution)
        tasks = [(source, entry["source"], root / entry["file"], meta, skip_failures) for entry, meta in jobs]
        _assemble(root, index_name, settings, jobs, stored, tasks, _build_task, known, workers=workers,
                  desc=f"files -> {resolution}^3", progress=progress)
    return root


# Keys of a settings block that may change between two builds of one directory (the folder grew).
_UNCLAIMED = ("categories", "sources", "sources_sha256")


def _check_workers(workers) -> int:
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise DatasetError(f"workers must be a positive integer, got {workers!r}")
    return int(workers)


def _assemble(root: Path, index_name: str, settings: dict, jobs: list, stored: list, tasks: list, make,
              known: list[dict], workers: int = 1, desc: str = "files", progress: bool = True) -> None:
    """Write every missing shape file of ``jobs`` into ``root`` and then its complete index and failure report.

    The core of a build and of a merge. ``jobs`` are (index entry without n_faces, shape meta) in index order,
    ``stored`` the face count of each shape file already valid (None: to make), ``tasks[k]`` what
    ``make(tasks[k])`` takes to write shape ``k`` (a module-level function, so that a worker process can run it):
    it returns (face count, None), or (None, one-line reason) for a file that cannot be made. ``known`` are
    failures taken as they are (``{"source", "source_sha256", "reason"}``). The caller holds the lock.
    """
    (root / SHAPES_DIR).mkdir(exist_ok=True)
    for stale in [*root.glob(".*.tmp"), *(root / SHAPES_DIR).glob(".*.tmp")]:
        stale.unlink()  # left by a killed process (we hold the lock: no one else is writing)
    # A complete index stays in place until the update is done: the set stays usable if the update fails
    # (a mesh with no inside is only found while building) or is killed, and a rerun resumes it from the
    # shape files. A first build (or an interrupted one) shows its progress in an incomplete index instead.
    updating = _is_complete(root, index_name)
    if not updating:
        _write(root, index_name, settings, len(jobs), [], complete=False)
    todo = [task for task, n in zip(tasks, stored) if n is None]
    entries: list[dict] = []
    failures = list(known)
    built = 0
    pool = None
    if workers > 1 and len(todo) > 1:
        pool = ProcessPoolExecutor(min(workers, len(todo)), mp_context=_worker_context(), initializer=_watch_parent,
                                   initargs=(os.getpid(),))
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc, unit="file", disable=not progress)
    try:
        # results come back in index order, each as soon as it and those before it are done
        fresh = pool.map(make, todo, chunksize=1) if pool else map(make, todo)
        for (entry, _), n_faces in zip(jobs, stored):
            if n_faces is None:
                n_faces, reason = next(fresh)
                built += 1
                bar.update()
                if reason is not None:
                    failures.append({"source": entry["source"], "source_sha256": entry["source_sha256"],
                                     "reason": reason})
                    bar.set_postfix(failed=len(failures) - len(known))
                    continue
                if built % INDEX_EVERY == 0 and not updating:
                    _write(root, index_name, settings, len(jobs), entries, complete=False)
            entries.append({**entry, "n_faces": n_faces})
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)  # on an error or Ctrl-C/SIGTERM too: no worker outlives the build
    failures.sort(key=lambda f: f["source"])  # the order of the sources, whoever built them
    _write_failures(root, failures)  # before the index: a complete index means its report is current
    _write(root, index_name, settings, len(entries), entries, complete=True,
           failures=failures if index_name == SHARD_INDEX else None)
    # after the new index (until it is written, the old one may still list them); the shape file of a source that
    # now fails goes too: it is an older version of that file
    _remove_orphans(root, [(entry, None) for entry in entries])


def _claim_dir(root: Path, claimed: dict, index_name: str) -> None:
    """:func:`~poclab.data.dataset._claim` for a data set, or its like for a shard directory."""
    if index_name == INDEX_FILE:
        if (root / SHARD_INDEX).is_file():
            raise DatasetError(f"{root} holds a shard (its {SHARD_INDEX}), not a data set; build into another --out "
                               f"or join the shards with `poclab dataset merge`")
        _claim(root, claimed)
        return
    if (root / INDEX_FILE).is_file():
        raise DatasetError(f"{root} holds a data set, not a shard; build the shard into another --out")
    _claim(root, claimed, SHARD_INDEX, read_shard, "shard")


def _read(root: Path, index_name: str) -> dict:
    return read_index(root) if index_name == INDEX_FILE else read_shard(root)


def _write(root: Path, index_name: str, settings: dict, count: int, entries: list[dict], complete: bool,
           failures: list[dict] | None = None) -> None:
    """Write the index (``index.json``, or a shard's ``shard.json`` with its failures too), atomically."""
    if index_name == INDEX_FILE:
        _write_index(root, settings, count, entries, complete)
        return
    index = {**settings, "count": count, "complete": complete, "shapes": entries, "failures": failures or []}
    atomic_write(root / index_name, lambda f: f.write(json.dumps(index, indent=1).encode()))


def read_shard(root: str | os.PathLike) -> dict:
    """The parsed ``shard.json`` of a shard directory; DatasetError if missing, corrupt or foreign."""
    root = Path(root)
    path = root / SHARD_INDEX
    if not path.is_file():
        hint = ("it holds a data set, not a shard" if (root / INDEX_FILE).is_file()
                else f"build it with `poclab dataset meshes SOURCE --shard I/N --out {root}`")
        raise DatasetError(f"{root} holds no shard ({SHARD_INDEX} missing); {hint}")
    try:
        index = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path} is unreadable ({exc}); delete {root} and rebuild that shard") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT_NAME or index.get("source") != SOURCE_KIND:
        raise DatasetError(f"{path} is not the index of a poclab shard; pick another directory")
    if index.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{root} uses data set format {index.get('format_version')}, this poclab reads "
                           f"{FORMAT_VERSION}; delete it and rebuild that shard")
    shard = index.get("shard")
    problem = _index_problem(index)
    if problem is None and not (isinstance(shard, dict) and _is_count(shard.get("count"))
                                and _is_count(shard.get("index")) and shard["index"] < shard["count"]):
        problem = f"'shard' {shard!r} is not {{'index': i, 'count': n}} with 0 <= i < n"
    if problem is None and not (_is_count(index.get("sources")) and isinstance(index.get("sources_sha256"), str)):
        problem = "no 'sources' count and 'sources_sha256'"
    failures = index.get("failures")
    if problem is None and not (isinstance(failures, list) and all(
            isinstance(f, dict) and all(isinstance(f.get(k), str) for k in _FAILURE_KEYS) for f in failures)):
        problem = "'failures' is not a list of source, source_sha256 and reason"
    if problem:
        raise DatasetError(f"{path} is damaged ({problem}); delete {root} and rebuild that shard")
    return index


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _remove_orphans(root: Path, jobs) -> None:
    """Delete the shape files this module wrote whose source file is gone (not one of ``jobs``)."""
    kept = {root / entry["file"] for entry, _ in jobs}
    for orphan in (root / SHAPES_DIR).glob("*.npz"):
        if orphan not in kept and _is_ours(orphan):
            orphan.unlink()


def _is_complete(root: Path, index_name: str = INDEX_FILE) -> bool:
    """Whether ``root`` holds the index of a complete data set or shard (the settings are checked by the claim)."""
    return (root / index_name).is_file() and bool(_read(root, index_name).get("complete"))


def _jobs(source: Path, sources, resolution: int, seed: int, fractions, sign: str,
          shard: tuple[int, int] | None = None) -> list[tuple[dict, dict]]:
    """(index entry without n_faces, shape meta) per source file (of ``shard`` only, if given), in order.

    The shape file is named after the source's path, not its rank, so that files added to a category reuse the
    shapes already built for the others (their rank, id and split may change; their file does not). Ranks, ids
    and splits count every file of the folder, in one shard too (and a file that fails keeps its rank), so that
    they are the same however the build is cut.
    """
    rank: dict[str, int] = defaultdict(int)
    jobs = []
    for relative, category in sources:
        k = rank[category]
        rank[category] += 1
        name = relative.as_posix()
        if shard is not None and shard_of(name, shard[1]) != shard[0]:
            continue  # another shard's: not even read (hashing every file in every shard would not scale)
        digest = _sha256(source / relative)
        entry = {"id": f"{category}-{k:06d}", "category": category, "split": shape_split(seed, category, k, fractions),
                 "file": f"{SHAPES_DIR}/{category}-{hashlib.sha256(name.encode()).hexdigest()[:16]}.npz",
                 "source": name, "source_sha256": digest}
        meta = {"source": name, "source_sha256": digest, "resolution": resolution, "category": category,
                "sdf_sign": sign}
        jobs.append((entry, meta))
    return jobs


def _up_to_date(root: Path, index_name: str, settings: dict, jobs, known: list[dict]) -> bool:
    """Whether ``root``'s index is complete and lists exactly these sources with these contents and settings, and
    its failure report exactly the ``known`` failures."""
    if not (root / index_name).is_file():
        return False
    index = _read(root, index_name)
    if not index.get("complete") or any(index.get(k) != v for k, v in settings.items()):
        return False
    if _read_failures(root) != known or (index_name == SHARD_INDEX and index["failures"] != known):
        return False
    listed = [{k: e.get(k) for k in entry} for e, (entry, _) in zip(index["shapes"], jobs)]
    return len(index["shapes"]) == len(jobs) and listed == [entry for entry, _ in jobs] \
        and all((root / entry["file"]).is_file() for entry, _ in jobs)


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
    if (path / SHARD_INDEX).is_file():  # its shape files are .npz, but not sources
        raise DatasetError(f"{path} is one shard of a data set; join all the shards with `poclab dataset merge "
                           "SHARD_DIR... --out DIR` and pass that DIR")
    if (path / INDEX_FILE).is_file() or not holds_source_files(path):
        return path
    return build_mesh_dataset(path, files_dataset_dir(path, resolution), resolution=resolution, progress=progress)


