"""Building a data set from files in shards, and joining the shards: the scale-out of ``poclab dataset meshes``.

A build cut in ``n`` shards gives each source file to one shard, :func:`~poclab.data.mesh_dataset.shard_of` (the
SHA-256 of its path relative to the source folder, modulo ``n``): the shard a file goes to depends on nothing else,
so adding files moves none. Shard ``i`` (``--shard i/n``, counted from 0, say one task of a SLURM job array) is
built by :func:`~poclab.data.mesh_dataset.build_mesh_dataset` like a whole set (resumable, with a lock, workers,
a failure report) into a directory of its own, which holds

- ``shard.json``: the settings block of ``index.json`` plus ``shard`` (``{"index": i, "count": n}``), ``sources``
  and ``sources_sha256`` (how many files the whole folder holds, and the SHA-256 of their sorted relative paths,
  one a line), then ``count``, ``complete`` and ``shapes`` as in ``index.json`` (the shard's own entries, whose ids
  and splits already count every file of the folder) and ``failures`` (the shard's failure report);
- ``shapes/``, its shape files, and ``failures.json`` when some files failed.

It has no ``index.json``, so that no reader takes one shard for the whole set. :func:`merge_shards` checks that the
shards are all ``n`` of one build (same settings, same file list, each once, each complete) and writes the data set
a one-machine build would have written, file for file: the same shape files, ``index.json`` and ``failures.json``.
A merge is resumable like a build: rerun it after an interruption, or after rebuilding some shards.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path
from typing import Sequence

from poclab.atomic import atomic_write
from poclab.data.dataset import INDEX_FILE, LOCK_FILE, SHAPES_DIR, SPLITS, _stored_faces
from poclab.data.mesh_dataset import (_UNCLAIMED, _assemble, _claim_dir, _locked, _up_to_date, file_settings,
                                      read_shard)
from poclab.errors import DatasetError

_SHARD_TEXT = re.compile(r"\s*(\d+)\s*/\s*(\d+)\s*")


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` (shard I of N, counted from 0) as (I, N); DatasetError for anything else."""
    match = _SHARD_TEXT.fullmatch(text)
    if not match:
        raise DatasetError(f"--shard {text!r} must be I/N: shard I of N, counted from 0 (0/4 to 3/4; in a SLURM job "
                           "array $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT with --array=0-<N-1>)")
    i, n = int(match[1]), int(match[2])
    if n < 1 or i >= n:
        raise DatasetError(f"--shard {text}: shard I of N needs 0 <= I < N (shards are counted from 0, so the last "
                           f"of {max(n, 1)} is {max(n, 1) - 1}/{max(n, 1)})")
    return i, n


def merge_shards(shard_dirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike, progress: bool = True) -> Path:
    """Join the shard directories of one build into the data set ``out_dir``; returns ``out_dir``.

    The result is what ``build_mesh_dataset`` on one machine writes, byte for byte: each shape file is copied as
    it is, the index lists every shard's entries in the order of the source files, and ``failures.json`` every
    shard's failures. Shape files already in ``out_dir`` are kept (a merge resumes), others there are removed.

    Raises:
        DatasetError: no shard given; a directory is not a complete shard; the shards differ in settings or file
            list, overlap (one shard twice, or a file in two), or some are missing; a shard's shape file is missing
            or damaged; ``out_dir`` holds another data set or other files.
    """
    if not shard_dirs:
        raise DatasetError("no shard directory given; pass every SHARD_DIR of the build (one per --shard I/N)")
    shards = [(Path(d), read_shard(d)) for d in shard_dirs]
    for path, index in shards:
        if not index["complete"]:
            i, n = index["shard"]["index"], index["shard"]["count"]
            raise DatasetError(f"shard {i}/{n} in {path} is incomplete; finish it with `poclab dataset meshes SOURCE "
                               f"--shard {i}/{n} --out {path}` (same settings), then merge again")
    first_path, first = shards[0]
    compared = [k for k in first if k not in ("shard", "count", "complete", "shapes", "failures")]
    seen: dict[int, Path] = {}
    for path, index in shards:
        differing = [k for k in compared if index.get(k) != first.get(k)]
        if index["shard"]["count"] != first["shard"]["count"]:
            differing.insert(0, "shard count")
        if differing:
            what = ", ".join(differing)
            hint = ("the source folder changed between their builds; rebuild the older shards"
                    if set(differing) <= set(_UNCLAIMED) else "build every shard with the same options")
            raise DatasetError(f"shards {first_path} and {path} are not of one build (they differ in {what}); {hint}")
        i = index["shard"]["index"]
        if i in seen:
            raise DatasetError(f"{seen[i]} and {path} are both shard {i}/{first['shard']['count']}; give each shard "
                               "once")
        seen[i] = path
    n = first["shard"]["count"]
    missing = [f"{i}/{n}" for i in range(n) if i not in seen]
    if missing:
        raise DatasetError(f"shard{'s' if len(missing) > 1 else ''} {', '.join(missing)} missing: a merge needs all "
                           f"{n} shards of the build")

    owner: dict[str, Path] = {}  # source file -> the shard listing it
    jobs, failures = [], []
    for path, index in shards:
        for item in [*index["shapes"], *index["failures"]]:
            if item["source"] in owner:
                raise DatasetError(f"{item['source']} is in both {owner[item['source']]} and {path}; the shards "
                                   "overlap: rebuild them from one source folder")
            owner[item["source"]] = path
        failures.extend(index["failures"])
        for entry in index["shapes"]:
            entry = dict(entry)
            n_faces = entry.pop("n_faces", None)
            meta = {"source": entry["source"], "source_sha256": entry["source_sha256"],
                    "resolution": first["resolution"], "category": entry["category"], "sdf_sign": first["sdf_sign"]}
            jobs.append((entry, meta, path / entry["file"], n_faces))
    if len(owner) != first["sources"]:
        raise DatasetError(f"the shards list {len(owner)} of the {first['sources']} source files of their build; "
                           "one of them is damaged: rebuild it")
    # one-machine order: by relative path, as find_sources sorts the folder
    jobs.sort(key=lambda job: job[0]["source"])
    failures.sort(key=lambda failure: failure["source"])
    for entry, meta, shard_file, n_faces in jobs:
        if _stored_faces(shard_file, meta) != n_faces:  # checked before anything is written
            raise DatasetError(f"shard file {shard_file} is missing or damaged; rerun the build of "
                               f"{owner[meta['source']]} (it rebuilds only that file), then merge again")

    settings = file_settings(first["resolution"], first["seed"], [first["splits"][s] for s in SPLITS],
                             first["sdf_sign"], first["categories"])
    root = Path(out_dir)
    resolved = root.resolve()
    for path, _ in shards:
        if resolved == path.resolve():
            raise DatasetError(f"--out {root} is one of the shards; merge into a new directory")
    claimed = {key: value for key, value in settings.items() if key not in _UNCLAIMED}
    _claim_dir(root, claimed, INDEX_FILE)
    root.mkdir(parents=True, exist_ok=True)
    with _locked(root / LOCK_FILE):
        _claim_dir(root, claimed, INDEX_FILE)
        plain = [(entry, meta) for entry, meta, _, _ in jobs]
        if _up_to_date(root, INDEX_FILE, settings, plain, failures):
            return root
        stored = [_stored_faces(root / entry["file"], meta) for entry, meta in plain]
        tasks = [(shard_file, root / entry["file"], n_faces) for entry, _, shard_file, n_faces in jobs]
        (root / SHAPES_DIR).mkdir(exist_ok=True)
        _assemble(root, INDEX_FILE, settings, plain, stored, tasks, _copy_shape, failures,
                  desc=f"merging {n} shards", progress=progress)
    return root


def _copy_shape(task: tuple[Path, Path, int]) -> tuple[int, None]:
    """Copy one shard's shape file into the data set, bytes unchanged, atomically; (its face count, None)."""
    source, target, n_faces = task
    with open(source, "rb") as handle:
        atomic_write(target, lambda out: shutil.copyfileobj(handle, out))
    return n_faces, None
