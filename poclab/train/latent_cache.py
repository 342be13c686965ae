"""Frozen P-VAE means of every shape's grid tiles, computed once and cached on disk for SLT training.

The SLT learns to predict the encoder means of complete shapes (paper section 3.2); the P-VAE is frozen, so encoding
every shape again at every step would only burn time. ``<cache>/latents-<key>.npy`` holds an (S, T, D) float32 array:
S shapes in the order given, T = (N/p)^3 tokens in row-major tile order, D = token size. ``key`` hashes the P-VAE
checkpoint's bytes and the data set's contents, so retraining either gives a new cache instead of a stale one. A
cache file that cannot be read or holds another array (truncated by a full disk, overwritten) is said on stderr and
computed again.

The cache is opened memory-mapped (copy-on-write: an array that a caller writes to changes its own pages, never the
file), so the processes of one node share one copy of it in the operating system's page cache and a training
process reads only its batches' rows; at the paper's preset a shape's latents are 1 MiB (64 x 4096 float32), the
latents of ShapeNet some 50 GB. Under ``torchrun`` (``dist``) the shapes are encoded in parallel: rank r encodes
the resumable parts (chunks of :data:`CHUNK_SHAPES` consecutive shapes) c with c % world == r, then rank 0 joins the
parts in order into the final file (streamed, written atomically) while the others wait, and every rank opens it.
The parts do not depend on the number of processes, so an interrupted build resumes on any number of them.

SLT-AD trains towards *refined* codes instead (paper appendix A.1): with ``refine`` settings, the cache holds the
codes of :func:`poclab.complete.refine.refine_codes` in ``<cache>/refined-<key>.npy``, the key also hashing the
settings. Shape s is refined with the seed ``SeedSequence([settings.seed, s])``, so each shape gets its own noise and
the cache is reproducible. Refinement runs the decoder forward and backward once per Adam step (200 steps per shape
at the paper's settings, appendix E.2; timings in ``docs/performance.md``), far more work per shape than one
encoding, so every refined shape is its own resumable part.
"""

from __future__ import annotations

import mmap
import os
import shutil
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from poclab.atomic import atomic_write
from poclab.errors import CheckpointError, DatasetError
from poclab.models.checkpoint import file_sha256, load_checkpoint
from poclab.models.config import ModelConfig
from poclab.models.grid_codes import encode_grid
from poclab.train.cache_keys import cache_key, dataset_fingerprint
from poclab.train.engine import Distributed
from poclab.complete.refine import RefineSettings, refine_codes

CHUNK_SHAPES = 32  # shapes per resumable part file


def load_frozen_pvae(vae_checkpoint: str | os.PathLike, config: ModelConfig):
    """The P-VAE of a checkpoint, checked to be the P-VAE of ``config`` (same preset, resolution and architecture)."""
    loaded = load_checkpoint(vae_checkpoint, "pvae", expect_preset=config.name, expect_resolution=config.resolution)
    if loaded.config.vae != config.vae:
        raise CheckpointError(
            f"{vae_checkpoint} holds a P-VAE of another architecture than preset {config.name!r}; "
            "train the P-VAE with the same preset"
        )
    model = loaded.model
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model


def refined_shape_latents(model, sdf: np.ndarray, config: ModelConfig, settings: RefineSettings, index: int):
    """(T, D) float32 refined codes of shape ``index`` (its own noise seed, see the module docstring)."""
    seed = int(np.random.SeedSequence([settings.seed, index]).generate_state(1)[0])
    result = refine_codes(model, sdf, settings.steps, settings.lr, settings.noise, seed,
                          resolution=config.resolution, record_every=settings.steps)
    return result.codes.numpy()


def latent_cache_path(cache_dir: str | os.PathLike, vae_checkpoint: str | os.PathLike, data_fingerprint: str,
                      refine: RefineSettings | None = None) -> Path:
    """Where the cache of these shapes (``dataset_fingerprint(records)``), this P-VAE file and these refinement
    settings lives (it may not exist yet)."""
    identity = {"pvae": file_sha256(vae_checkpoint), "data": data_fingerprint}
    if refine is not None:
        identity["refine"] = asdict(refine)
    prefix = "latents" if refine is None else "refined"
    return Path(cache_dir) / f"{prefix}-{cache_key(identity, sort_keys=False)}.npy"


def _file_map(array: np.ndarray) -> bool:
    """Whether ``array`` is the whole C-ordered array of an .npy file's memory map (as ``np.load`` opens it)."""
    return (isinstance(array, np.memmap) and isinstance(array.base, mmap.mmap) and bool(array.filename)
            and array.flags.c_contiguous and array.ndim >= 1)


def read_only(cache: np.ndarray) -> np.ndarray:
    """The read-only memory map of the file of a cache's map (the arrays that :func:`read_rows` reads from the
    file), or ``cache`` itself when it is not the whole map of a file."""
    return np.load(cache.filename, mmap_mode="r", allow_pickle=False) if _file_map(cache) else cache


def read_rows(cache: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """``cache[indices]`` as an array of its own, for a training batch.

    From a cache file's memory map (as :func:`build_latent_cache` and
    :func:`~poclab.train.truth_tile_cache.build_truth_tile_cache` return them) the rows are read from the file
    into the new array, not through the map: the file's pages stay in the operating system's page cache, shared
    by every process of the node, and never become part of this process's resident memory, so a process that reads
    every row of a cache in an epoch does not grow by the cache's size. Any other array, a copy-on-write map
    included (:func:`read_only` gives the read-only map of its file), is indexed.
    """
    indices = np.asarray(indices, np.int64).reshape(-1)
    if not _file_map(cache) or cache.mode == "c":  # a copy-on-write map may hold rows the file does not
        return np.array(cache[indices], copy=True)
    if indices.size and (indices.min() < -len(cache) or indices.max() >= len(cache)):
        raise IndexError(f"row {indices.max() if indices.max() >= len(cache) else indices.min()} is out of range "
                         f"for a cache of {len(cache)} rows")
    indices = np.where(indices < 0, indices + len(cache), indices)
    out = np.empty((len(indices), *cache.shape[1:]), cache.dtype)
    row_bytes = out[0].nbytes if len(out) else 0
    with open(cache.filename, "rb", buffering=0) as handle:
        for k, row in enumerate(indices):
            view, done = memoryview(out[k]).cast("B"), 0
            while done < row_bytes:  # a regular file reads whole rows; the loop only guards against short reads
                handle.seek(cache.offset + int(row) * row_bytes + done)
                got = handle.readinto(view[done:])
                if not got:
                    raise OSError(f"{cache.filename} ended before row {row}: the cache file was cut short")
                done += got
    return out


def build_latent_cache(
    records: Sequence,
    vae_checkpoint: str | os.PathLike,
    config: ModelConfig,
    cache_dir: str | os.PathLike,
    progress: bool = True,
    refine: RefineSettings | None = None,
    data_fingerprint: str | None = None,
    dist: Distributed | None = None,
) -> np.ndarray:
    """(S, T, D) float32 latents of ``records`` from the cache, memory-mapped, computing (resumably, atomically)
    what is missing.

    The encoder means, or with ``refine`` the refined codes (see the module docstring). ``data_fingerprint`` is
    ``dataset_fingerprint(records)`` when the caller has it already (it hashes every shape's arrays). With ``dist``
    (a run of several processes) every rank must call it: each encodes its share and rank 0 writes the cache.

    Raises:
        DatasetError: ``records`` is empty.
    """
    if len(records) == 0:
        raise DatasetError("no shapes to encode: the split is empty; pass a data set whose split holds shapes (--data)")
    dist = dist or Distributed()
    final = latent_cache_path(cache_dir, vae_checkpoint, data_fingerprint or dataset_fingerprint(records), refine)
    chunk = CHUNK_SHAPES if refine is None else 1
    token_shape = (config.n_tokens, config.vae.token_dim)
    shape = (len(records), *token_shape)
    cached = _read_cached(final, shape) if final.is_file() else None
    if not dist.any(cached is None):  # every rank has it (or every rank computes it again)
        return cached
    del cached
    parts = final.with_suffix(".parts")
    parts.mkdir(parents=True, exist_ok=True)
    chunks = range(0, len(records), chunk)
    mine = chunks[dist.rank :: dist.world_size]
    desc = "encode shapes" if refine is None else "refine shapes"
    model = None
    for start in tqdm(mine, desc=desc, unit="chunk" if refine is None else "shape",
                      disable=not (progress and dist.is_main)):
        part = parts / f"{start:06d}.npy"
        size = min(chunk, len(records) - start)
        if part.is_file() and _read_cached(part, (size, *token_shape)) is not None:
            continue  # done by an earlier, interrupted build
        if model is None:  # the means on the rank's device (its GPU under torchrun); refinement on the CPU
            model = load_frozen_pvae(vae_checkpoint, config)
            if refine is None:
                model = model.to(dist.device)
        if refine is None:  # encoder means (encode_tiles runs without gradients)
            latents = np.stack([encode_grid(model, r.sdf, config.resolution).numpy()
                                for r in records[start : start + chunk]])
        else:
            latents = refined_shape_latents(model, records[start].sdf, config, refine, start)[None]
        # float32 whatever the model computed in, or the next read would refuse the file as the wrong dtype
        _atomic_save(part, np.asarray(latents, np.float32))
    dist.barrier()  # every part is written
    if dist.is_main:
        _join_parts(final, [parts / f"{start:06d}.npy" for start in chunks], shape)
        for start in chunks:
            (parts / f"{start:06d}.npy").unlink()
        parts.rmdir()
    dist.barrier()  # the cache is in place
    return _read_cached(final, shape)


def _join_parts(final: Path, paths: Sequence[Path], shape: tuple[int, ...]) -> None:
    """Write the parts' arrays (float32, C order: as :func:`_read_cached` found them), in order, as one .npy file of
    ``shape``, atomically: the header np.save writes, then each part's data, copied through a small buffer (neither
    the cache nor a part is ever whole in memory, mapped or read)."""
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)), "fortran_order": False, "shape": shape}

    def write(handle) -> None:
        np.lib.format.write_array_header_1_0(handle, header)
        for path in paths:
            with open(path, "rb") as part:
                version = np.lib.format.read_magic(part)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                read_header(part)  # leaves the file at its data
                shutil.copyfileobj(part, handle, 1 << 20)

    atomic_write(final, write)


def _read_cached(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    """The float32 array of ``shape`` in a cache file (memory-mapped, copy-on-write), or None (said on stderr) when the file is unreadable or holds
    anything else: a cache can always be computed again, so a damaged file (truncated by a full disk, overwritten,
    emptied) costs the time to recompute it, not the run."""
    try:
        loaded = np.load(path, mmap_mode="c", allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, EOFError, OSError, UnpicklingError... for damaged files
        problem = f"is unreadable ({type(exc).__name__})"
    else:
        if isinstance(loaded, np.ndarray) and loaded.dtype == np.float32 and loaded.shape == shape:
            return loaded
        if isinstance(loaded, np.lib.npyio.NpzFile):  # a zip archive, not one .npy array
            loaded.close()
            problem = "is an .npz archive, not an array"
        else:
            problem = f"holds a {loaded.dtype} array of shape {loaded.shape}, not float32 {shape}"
    print(f"poclab: latent cache file {path} {problem}; computing it again", file=sys.stderr)
    return None


def _atomic_save(path: Path, array: np.ndarray) -> None:
    atomic_write(path, lambda handle: np.save(handle, array))
