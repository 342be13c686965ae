"""The procedural shape data set on disk: build it once (resumably), then load shapes by split.

Layout (documented in ``FORMAT.md`` next to this file)::

    root/index.json           settings, generator version and one entry per shape (id, category, split, file, ...)
    root/shapes/<id>.npz      sdf (N, N, N) float32, vertices (V, 3) float32, faces (F, 3) int32, category, meta

Shape ``i`` is drawn from ``SeedSequence(seed, spawn_key=(i,))`` and has category ``categories[i % len(categories)]``
(round-robin, so categories stay balanced); its split depends only on (seed, category, its rank in the category).
None of that depends on ``count``: a data set of 400 shapes is the first 400 of one of 800, and growing a directory
keeps every shape already built. Every file is written atomically (temporary file, then ``os.replace``).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import trimesh
from tqdm.auto import tqdm

from poclab.atomic import atomic_write, is_partial_write
from poclab.data.shapes import CATEGORIES, GENERATOR_VERSION, check_categories, make_shape
from poclab.errors import DatasetError
from poclab.geometry.grid import check_resolution
from poclab.geometry.mesh_io import MESH_FORMATS
from poclab.geometry.sdf import mesh_to_sdf

FORMAT_NAME = "poclab-shapes"
FORMAT_VERSION = 1
INDEX_FILE = "index.json"
SHAPES_DIR = "shapes"
# The files `poclab dataset meshes` reads (poclab.data.mesh_dataset): meshes, and SDF grids from `poclab sdf`.
SOURCE_FORMATS = (*MESH_FORMATS, ".npz")
LOCK_FILE = ".lock"  # held while a process builds a data set from files (poclab.data.mesh_dataset)
SPLITS = ("train", "val", "test")
SIGN_METHOD = "winding"
# 80 shapes per category: enough for the tiny CPU models to learn shape rather than memorize a template.
DEFAULT_COUNT = 640
# Splits are dealt per category in shuffled blocks of this many shapes, so every block has exact proportions.
SPLIT_BLOCK = 20
# What reading a missing, truncated or foreign .npz raises.
_UNREADABLE = (OSError, KeyError, ValueError, EOFError, zlib.error, zipfile.BadZipFile)
# Rewrite the partial index after this many new shapes, so an interrupted build shows its progress.
INDEX_EVERY = 25


@dataclass(frozen=True)
class ShapeRecord:
    """One stored shape: ``sdf`` (N, N, N) float32 negative inside, and its mesh in cube coordinates."""

    id: str
    category: str
    split: str
    sdf: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray

    def mesh(self) -> trimesh.Trimesh:
        """The watertight source mesh as a trimesh (float64 vertices in cube coordinates)."""
        return trimesh.Trimesh(np.asarray(self.vertices, np.float64), np.asarray(self.faces, np.int64), process=False)


def shape_seed(seed: int, index: int) -> np.random.SeedSequence:
    """The seed of shape ``index`` of a data set built with ``seed``."""
    return np.random.SeedSequence(seed, spawn_key=(index,))


def shape_id(index: int, category: str) -> str:
    return f"{index:06d}-{category}"


def split_pattern(splits: Sequence[float]) -> list[str]:
    """SPLIT_BLOCK split names in the given proportions (largest-remainder rounding)."""
    quotas = np.asarray(splits, dtype=float) * SPLIT_BLOCK
    counts = np.floor(quotas).astype(int)
    for k in np.argsort(-(quotas - counts), kind="stable")[: SPLIT_BLOCK - counts.sum()]:
        counts[k] += 1
    return [name for name, n in zip(SPLITS, counts) for _ in range(n)]


def shape_split(seed: int, category: str, rank: int, splits: Sequence[float]) -> str:
    """Split of the ``rank``-th shape of ``category``: a seeded shuffle of :func:`split_pattern` per block."""
    block, position = divmod(rank, SPLIT_BLOCK)
    # A spawn key of length 3 never collides with the shapes' own keys (length 1).
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1, zlib.crc32(category.encode()), block)))
    return split_pattern(splits)[rng.permutation(SPLIT_BLOCK)[position]]


def _check_splits(splits: Sequence[float]) -> tuple[float, float, float]:
    message = (f"splits {splits!r} must be three finite fractions (train, val, test) summing to 1, train > 0 and "
               "val, test >= 0, e.g. 0.8,0.1,0.1")
    try:
        values = tuple(float(s) for s in splits)
    except (TypeError, ValueError):
        raise DatasetError(message) from None
    # every comparison with NaN is false, so finiteness is checked first: a NaN would pass the others
    if (len(values) != 3 or not all(math.isfinite(v) for v in values) or min(values) < 0
            or abs(sum(values) - 1.0) > 1e-6 or values[0] <= 0):
        raise DatasetError(message)
    return values


def _settings(resolution: int, seed: int, categories: tuple[str, ...], splits: tuple[float, ...]) -> dict:
    """What a directory's shapes depend on; a rebuild must match it exactly (``count`` may differ)."""
    return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "generator_version": GENERATOR_VERSION,
            "sdf_sign": SIGN_METHOD, "resolution": resolution, "seed": seed, "categories": list(categories),
            "splits": dict(zip(SPLITS, splits))}


def _write_index(root: Path, settings: dict, count: int, entries: list[dict], complete: bool) -> None:
    index = {**settings, "count": count, "complete": complete, "shapes": entries}
    atomic_write(root / INDEX_FILE, lambda f: f.write(json.dumps(index, indent=1).encode()))


def read_index(root: str | os.PathLike) -> dict:
    """The parsed ``index.json`` of a data set directory; DatasetError if missing, corrupt or foreign."""
    path = Path(root) / INDEX_FILE
    if not path.is_file():
        hint = f"build one with `poclab dataset synthetic --out {root}`"
        if holds_source_files(Path(root)):
            hint = (f"it holds meshes or SDF files: make a data set of them with `poclab dataset meshes {root} "
                    "--out DIR` and pass that DIR")
        raise DatasetError(f"{root} holds no data set ({INDEX_FILE} missing); {hint}")
    try:
        index = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path} is unreadable ({exc}); delete {root} and rebuild it") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path} is not a poclab shape data set index; pick another directory")
    if index.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{root} uses data set format {index.get('format_version')}, this poclab reads "
                           f"{FORMAT_VERSION}; delete it and rebuild")
    problem = _index_problem(index)
    if problem:
        raise DatasetError(f"{path} is damaged ({problem}); delete {root} and rebuild it")
    return index


# What the readers of an index take from it (``poclab dataset info``, ShapeDataset, the builders' resume checks);
# both builders write all of them from the first index on, interrupted builds included.
_INDEX_KEYS = ("generator_version", "sdf_sign", "resolution", "seed", "categories", "splits", "count", "complete",
               "shapes")
_ENTRY_KEYS = ("id", "category", "split", "file")


def _index_problem(index: dict) -> str | None:
    """What is wrong with the fields of an index that the readers use, or None: checked here once, so that a
    hand-edited or damaged index.json gives one clear error instead of a KeyError deep inside a reader."""
    def whole(value) -> bool:  # a JSON true is a Python int too, but no count or seed
        return isinstance(value, int) and not isinstance(value, bool)

    missing = [key for key in _INDEX_KEYS if key not in index]
    if missing:
        return f"no {', '.join(repr(k) for k in missing)}"
    if not whole(index["resolution"]) or index["resolution"] <= 0:
        return f"'resolution' {index['resolution']!r} is not a positive integer"
    if not whole(index["seed"]):
        return f"'seed' {index['seed']!r} is not an integer"
    if not whole(index["count"]) or index["count"] < 0:
        return f"'count' {index['count']!r} is not a number of shapes"
    if not isinstance(index["complete"], bool):
        return f"'complete' {index['complete']!r} is not true or false"
    if not isinstance(index["sdf_sign"], str):
        return f"'sdf_sign' {index['sdf_sign']!r} is not a name"
    if not isinstance(index["splits"], dict):
        return f"'splits' {index['splits']!r} is not a mapping of split names to fractions"
    categories = index["categories"]
    if not isinstance(categories, list) or not categories or not all(isinstance(c, str) for c in categories):
        return "'categories' is not a non-empty list of names"
    if not isinstance(index["shapes"], list):
        return f"'shapes' is a {type(index['shapes']).__name__}, not a list of shape entries"
    for k, entry in enumerate(index["shapes"]):
        if not isinstance(entry, dict):
            return f"shape entry {k} is not a mapping of id, category, split and file"
        lacking = [key for key in _ENTRY_KEYS if not isinstance(entry.get(key), str)]
        if lacking:
            return f"shape entry {k} has no {' or '.join(repr(key) for key in lacking)} name"
        if entry["split"] not in SPLITS:
            return f"shape entry {k} has the unknown split {entry['split']!r}"
    return None


def holds_source_files(root: Path, look_at: int = 10_000) -> bool:
    """Whether a directory (searched recursively, up to ``look_at`` entries) holds mesh or SDF .npz files."""
    if not root.is_dir():
        return False
    return any(p.suffix.lower() in SOURCE_FORMATS for p in itertools.islice(root.rglob("*"), look_at))


def _claim(root: Path, settings: dict, index_file: str = INDEX_FILE, read=None, what: str = "data set") -> None:
    """Refuse (DatasetError) a ``root`` that is not new, empty (but for a build's lock, shapes and another builder's
    temporary first index) or a build of these settings (``index_file``, ``read``, ``what``: those of a shard)."""
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root} is a file, not a directory; choose another --out")
    if (root / index_file).is_file():
        index = (read or read_index)(root)
        differing = [k for k, v in settings.items() if index.get(k) != v]
        if differing:
            found = ", ".join(f"{k}={index.get(k)!r}" for k in differing)
            raise DatasetError(f"{root} holds a {what} built with other settings ({found}); "
                               "pick another --out or delete that directory")
    elif root.is_dir() and not all(f.name in (SHAPES_DIR, LOCK_FILE) or is_partial_write(f) for f in root.iterdir()):
        raise DatasetError(f"{root} is not empty and is not a poclab {what}; choose a new or empty --out")


def _stored_faces(path: Path, meta: dict) -> int | None:
    """Face count of a valid existing shape file written with exactly ``meta``; None if missing or not valid."""
    try:
        with np.load(path) as data:
            if json.loads(str(data["meta"])) != meta or data["sdf"].shape != (meta["resolution"],) * 3:
                return None
            return int(data["faces"].shape[0])
    except _UNREADABLE:
        return None  # absent, truncated or foreign: build it again


def build_dataset(out_dir: str | os.PathLike, count: int, resolution: int = 64, seed: int = 0,
                  categories: Sequence[str] = CATEGORIES, splits: Sequence[float] = (0.8, 0.1, 0.1),
                  progress: bool = True, workers: int = 1) -> Path:
    """Build (or finish, or grow) the data set of ``count`` shapes in ``out_dir`` and return its path.

    Existing valid shape files are kept, so an interrupted build resumes where it stopped. A directory holding a
    data set with other settings (resolution, seed, categories, splits, generator version) raises DatasetError.
    ``workers`` > 1 builds shapes in that many processes; every shape depends only on its own seed, so the files
    are the same whatever the number of workers.
    """
    if not isinstance(count, (int, np.integer)) or count <= 0:
        raise DatasetError(f"count must be a positive integer, got {count!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise DatasetError(f"workers must be a positive integer, got {workers!r}")
    resolution = check_resolution(resolution)
    categories = check_categories(categories)
    fractions = _check_splits(splits)
    settings = _settings(resolution, int(seed), categories, fractions)
    root = Path(out_dir)
    _claim(root, settings)
    (root / SHAPES_DIR).mkdir(parents=True, exist_ok=True)
    for stale in [*root.glob(".*.tmp"), *(root / SHAPES_DIR).glob(".*.tmp")]:
        stale.unlink()  # left by a killed process (a Python exception removes its own)
    if not (root / INDEX_FILE).is_file():
        _write_index(root, settings, int(count), [], complete=False)

    jobs = []  # (index entry, meta) of every shape, in index order
    for index in range(int(count)):
        category = categories[index % len(categories)]
        sid = shape_id(index, category)
        split = shape_split(seed, category, index // len(categories), fractions)
        entry = {"id": sid, "category": category, "split": split, "file": f"{SHAPES_DIR}/{sid}.npz"}
        meta = {"index": index, "seed": int(seed), "resolution": resolution, "category": category,
                "generator_version": GENERATOR_VERSION, "sdf_sign": SIGN_METHOD}
        jobs.append((entry, meta))

    entries: list[dict] = []
    built = 0
    pool = ProcessPoolExecutor(int(workers), mp_context=get_context("spawn")) if workers > 1 else None
    try:
        # Files already valid are checked in this process; the rest are built here or in the pool, in index order.
        stored = [_stored_faces(root / entry["file"], meta) for entry, meta in jobs]
        missing = [(root / entry["file"], meta) for (entry, meta), n in zip(jobs, stored) if n is None]
        fresh = pool.map(_build_shape, missing, chunksize=1) if pool else map(_build_shape, missing)
        bar = tqdm(total=len(jobs), initial=len(jobs) - len(missing), desc=f"shapes {resolution}^3", unit="shape",
                   disable=not progress)
        for (entry, _), n_faces in zip(jobs, stored):
            if n_faces is None:
                n_faces = next(fresh)
                built += 1
                bar.update()
                if built % INDEX_EVERY == 0:
                    _write_index(root, settings, int(count), entries, complete=False)
            entries.append({**entry, "n_faces": n_faces})
        bar.close()
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    _write_index(root, settings, int(count), entries, complete=True)
    return root


def _build_shape(job: tuple[Path, dict]) -> int:
    """Generate shape ``meta["index"]`` and write it to ``path``; its face count. Runs in a worker process too."""
    path, meta = job
    mesh = make_shape(meta["category"], shape_seed(meta["seed"], meta["index"]))
    return _write_shape(path, mesh, meta["resolution"], meta)


def _write_shape(path: Path, mesh: trimesh.Trimesh, resolution: int, meta: dict) -> int:
    sdf = mesh_to_sdf(mesh, resolution, sign=SIGN_METHOD)
    return save_shape(path, sdf, mesh, mesh.metadata["variant"], meta)


def save_shape(path: Path, sdf: np.ndarray, mesh: trimesh.Trimesh, variant: str, meta: dict) -> int:
    """Write one shape file (the arrays of FORMAT.md), atomically; returns its face count."""
    arrays = {"sdf": np.asarray(sdf, np.float32), "vertices": np.asarray(mesh.vertices, np.float32),
              "faces": np.asarray(mesh.faces, np.int32), "category": np.array(meta["category"]),
              "variant": np.array(variant), "meta": np.array(json.dumps(meta, sort_keys=True))}
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))
    return len(mesh.faces)


def cache_root() -> Path:
    """Where built data sets live by default: ``$POCLAB_CACHE``, else ``~/.cache/poclab``."""
    return Path(os.environ.get("POCLAB_CACHE") or Path.home() / ".cache" / "poclab")


def default_dataset_dir(resolution: int = 64, seed: int = 0) -> Path:
    """``$POCLAB_CACHE/shapes-r<resolution>-s<seed>`` (default cache: ``~/.cache/poclab``)."""
    return cache_root() / f"shapes-r{check_resolution(resolution)}-s{int(seed)}"


def ensure_dataset(root=None, count: int = DEFAULT_COUNT, resolution: int = 64, seed: int = 0, progress=True) -> Path:
    """A complete data set of ``count`` shapes in ``root`` (default :func:`default_dataset_dir`), built first."""
    path = Path(root) if root is not None else default_dataset_dir(resolution, seed)
    if dataset_ready(path, count, resolution, seed):
        return path
    return build_dataset(path, count, resolution=resolution, seed=seed, progress=progress)


def dataset_ready(root: str | os.PathLike | None = None, count: int = DEFAULT_COUNT, resolution: int = 64,
                  seed: int = 0) -> bool:
    """Whether :func:`ensure_dataset` with these arguments would find a complete build (and so build nothing)."""
    path = Path(root) if root is not None else default_dataset_dir(resolution, seed)
    if not (path / INDEX_FILE).is_file():
        return False
    index = read_index(path)
    wanted = _settings(check_resolution(resolution), int(seed), CATEGORIES, (0.8, 0.1, 0.1))
    return bool(index.get("complete") and index.get("count") == count
                and all(index.get(k) == v for k, v in wanted.items()))


def open_split(root: str | os.PathLike, split: str, resolution: int) -> "ShapeDataset":
    """The ``split`` of the data set in ``root``, checked to exist and to hold ``resolution``^3 SDFs (DatasetError)."""
    if Path(root).is_file():
        raise DatasetError(f"{root} is a file, not a data set directory; pass the directory that `poclab dataset "
                           "synthetic` or `poclab dataset meshes` wrote (its index.json is inside)")
    if not Path(root).is_dir():
        raise DatasetError(f"data set directory {root} does not exist; build one with `poclab dataset synthetic`")
    shapes = ShapeDataset(root, split=split)
    if shapes.resolution != resolution:
        raise DatasetError(f"the data set {root} holds {shapes.resolution}^3 SDFs but the model works at "
                           f"{resolution}^3; build one with `poclab dataset "
                           f"{'meshes SOURCE' if shapes.index.get('source') else 'synthetic'} -r {resolution}` or "
                           "pick the matching preset")
    return shapes


class ShapeDataset(Sequence[ShapeRecord]):
    """The shapes of one split (``"train"``, ``"val"``, ``"test"`` or ``"all"``) of a built data set, ``categories``
    (None: all) filtering further. Indexing loads one shape file: a ShapeRecord."""

    def __init__(self, root: str | os.PathLike, split: str = "train", categories: Sequence[str] | None = None):
        if split not in (*SPLITS, "all"):
            raise DatasetError(f"unknown split {split!r}; use one of {', '.join(SPLITS)} or all")
        self.root = Path(root)
        self.index = read_index(self.root)
        from_files = bool(self.index.get("source"))  # built by `poclab dataset meshes`
        self._rebuild = rebuild = f"`poclab dataset {'meshes SOURCE' if from_files else 'synthetic'} --out {root} ...`"
        if not self.index.get("complete"):
            raise DatasetError(f"{root} is an interrupted build; finish it with {rebuild} using the same settings")
        if categories is None:
            wanted = tuple(self.index["categories"])
        else:  # a procedural set's names are checked against the generator's, a folder's are its own
            wanted = tuple(categories) if from_files else check_categories(categories)
        missing = [c for c in wanted if c not in self.index["categories"]]
        if missing:
            raise DatasetError(f"{root} has no shapes of {missing}; it holds {', '.join(self.index['categories'])}")
        self.split = split
        self.entries = [e for e in self.index["shapes"]
                        if e["category"] in wanted and (split == "all" or e["split"] == split)]

    @property
    def resolution(self) -> int:
        return int(self.index["resolution"])

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> ShapeRecord:  # type: ignore[override]
        entry = self.entries[i]
        path = self.root / entry["file"]
        try:
            with np.load(path) as data:
                return ShapeRecord(id=entry["id"], category=entry["category"], split=entry["split"],
                                   sdf=data["sdf"], vertices=data["vertices"], faces=data["faces"])
        except _UNREADABLE as exc:
            raise DatasetError(f"shape file {path} is missing or damaged ({exc}); rerun {self._rebuild} to rebuild "
                               "it") from None

    def __iter__(self) -> Iterator[ShapeRecord]:
        return (self[i] for i in range(len(self)))
