"""One source file to one shape file of a mesh data set, in a worker process, and the report of files that failed.

:func:`save_file_shape` writes a shape file with a fixed time stamp, so that builds of the same sources are the
same bytes whatever the number of workers or shards; :func:`read_failures` reads ``failures.json``, the files a
build skipped and why (:mod:`poclab.data.mesh_dataset`).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
import zipfile
from multiprocessing import forkserver, get_all_start_methods, get_context
from pathlib import Path

try:
    import fcntl
except ImportError:  # not on Windows: builds there are not locked
    fcntl = None

import numpy as np
import trimesh

from poclab.atomic import atomic_write
from poclab.errors import DatasetError, MeshError, SDFError
from poclab.geometry.marching import sdf_to_mesh
from poclab.geometry.mesh_io import load_mesh, normalize_mesh
from poclab.geometry.sdf import load_sdf_npz, mesh_to_sdf

SDF_FORMAT = ".npz"  # the suffix of SDF source files



FAILURES_FILE = "failures.json"  # the files a build skipped, and why


def _worker_context():
    """The multiprocessing context of the worker pool, its server started (call it early: it warms up meanwhile).

    Not fork: a forked copy of a process with threads (tqdm's, BLAS's, a notebook's) may deadlock. A fork server
    where the platform has one: a clean process that imports this module once, then forks each worker from itself,
    so that workers start at once instead of each spending a second or more importing (which would eat much of the
    gain on a small build). Elsewhere spawn.
    """
    if "forkserver" not in get_all_start_methods():
        return get_context("spawn")
    context = get_context("forkserver")
    context.set_forkserver_preload([__name__])  # no effect once the server runs (it has imported it then)
    forkserver.ensure_running()
    return context


def _watch_parent(build: int) -> None:
    """Pool initializer: end this worker once the build process ``build`` is gone. A build killed by SIGKILL cannot
    shut its pool down, and the workers (which hold both ends of the pool's queues, and keep the fork server alive
    too) would go on writing into a directory that a rerun now owns."""
    if os.name == "nt":
        return  # there os.kill(pid, 0) would end the build, not probe it (and Windows ends no pool this way)

    def watch() -> None:
        while _running(build):
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and has not exited (a zombie, not yet reaped by its parent, has)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists (another user's: the id was reused, which half a second makes unlikely)
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True  # no /proc (not Linux): kill(0) said it exists


def _build_task(task: tuple[Path, str, Path, dict, bool]) -> tuple[int | None, str | None]:
    """Make the shape file of one source file (runs in a worker process too): (face count, None), or, when the
    file cannot be used and failures are skipped, (None, the reason on one line, naming the file by its path
    relative to the source folder so that the report is the same wherever the folder is)."""
    source, name, out, meta, skip = task
    path = source / name
    try:
        return _write_file_shape(path, out, meta), None
    except DatasetError as exc:
        if not skip:
            raise
        return None, _file_error(path, exc).replace(str(path), name)


_FAILURE_KEYS = ("source", "source_sha256", "reason")


def _read_failures(root: Path) -> list[dict]:
    """The failures listed in ``root/failures.json`` (none if it is missing or unreadable: they are then retried)."""
    try:
        listed = json.loads((root / FAILURES_FILE).read_text())["failures"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        return []
    if not isinstance(listed, list):
        return []
    return [f for f in listed if isinstance(f, dict) and all(isinstance(f.get(k), str) for k in _FAILURE_KEYS)]


def _write_failures(root: Path, failures: list[dict]) -> None:
    """``root/failures.json`` listing ``failures`` in source order, or no such file when there are none."""
    path = root / FAILURES_FILE
    if not failures:
        path.unlink(missing_ok=True)  # a rerun after the files were fixed
        return
    report = {"failed": len(failures), "failures": failures}
    atomic_write(path, lambda f: f.write(json.dumps(report, indent=1).encode()))


def read_failures(root: str | os.PathLike) -> list[dict]:
    """The files a build of ``root`` skipped: ``{"source", "source_sha256", "reason"}`` each, in source order."""
    return _read_failures(Path(root))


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
        raise DatasetError(f"{_named(path, exc)}{_FIX_HINT}") from None
    return save_file_shape(out, sdf, mesh, variant, meta)


_FIX_HINT = "; fix or remove that file and run the command again (built files are kept)"


def _file_error(path: Path, exc: DatasetError) -> str:
    """The reason a file failed, on one line, without the advice to rerun (a failure report lists it instead)."""
    text = _named(path, exc)
    return text[: -len(_FIX_HINT)] if text.endswith(_FIX_HINT) else text


# Every member of a shape archive is stamped with this time (the earliest a zip can hold) instead of the time of
# writing, so that one source file gives the same bytes on any machine, at any time.
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def save_file_shape(path: Path, sdf: np.ndarray, mesh: trimesh.Trimesh, variant: str, meta: dict) -> int:
    """Write one shape file (the arrays of FORMAT.md, as :func:`~poclab.data.dataset.save_shape` does: the same
    compressed ``.npz`` that ``np.load`` reads) atomically and reproducibly, byte for byte; its face count."""
    arrays = {"sdf": np.asarray(sdf, np.float32), "vertices": np.asarray(mesh.vertices, np.float32),
              "faces": np.asarray(mesh.faces, np.int32), "category": np.array(meta["category"]),
              "variant": np.array(variant), "meta": np.array(json.dumps(meta, sort_keys=True))}

    def write(handle) -> None:
        with zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for key, value in arrays.items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_TIME)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16  # fixed too (mode bits)
                with archive.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, value, allow_pickle=False)

    atomic_write(path, write)
    return len(mesh.faces)
