"""Frozen P-VAE means of every shape's grid tiles, computed once and cached on disk for SLT training.

The SLT learns to predict the encoder means of complete shapes (paper section 3.2); the P-VAE is frozen, so encoding
every shape again at every step would only burn time. ``<cache>/latents-<key>.npy`` holds an (S, T, D) float32 array:
S shapes in the order given, T = (N/p)^3 tokens in row-major tile order, D = token size. ``key`` hashes the P-VAE
checkpoint's bytes and the data set's contents, so retraining either gives a new cache instead of a stale one. A
cache file that cannot be read or holds another array (truncated by a full disk, overwritten) is said on stderr and
computed again.

SLT-AD trains towards *refined* codes instead (paper appendix A.1): with ``refine`` settings, the cache holds the
codes of :func:`poclab.complete.refine.refine_codes` in ``<cache>/refined-<key>.npy``, the key also hashing the
settings. Shape s is refined with the seed ``SeedSequence([settings.seed, s])``, so each shape gets its own noise and
the cache is reproducible. Refinement runs the decoder forward and backward once per Adam step (200 steps per shape
at the paper's settings, appendix E.2; timings in ``docs/performance.md``), far more work per shape than one
encoding, so every refined shape is its own resumable part.
"""

from __future__ import annotations

import os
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


def build_latent_cache(
    records: Sequence,
    vae_checkpoint: str | os.PathLike,
    config: ModelConfig,
    cache_dir: str | os.PathLike,
    progress: bool = True,
    refine: RefineSettings | None = None,
    data_fingerprint: str | None = None,
) -> np.ndarray:
    """(S, T, D) float32 latents of ``records`` from the cache, computing (resumably, atomically) what is missing.

    The encoder means, or with ``refine`` the refined codes (see the module docstring). ``data_fingerprint`` is
    ``dataset_fingerprint(records)`` when the caller has it already (it hashes every shape's arrays).

    Raises:
        DatasetError: ``records`` is empty.
    """
    if len(records) == 0:
        raise DatasetError("no shapes to encode: the split is empty; pass a data set whose split holds shapes (--data)")
    identity = {"pvae": file_sha256(vae_checkpoint), "data": data_fingerprint or dataset_fingerprint(records)}
    if refine is not None:
        identity["refine"] = asdict(refine)
    key = cache_key(identity, sort_keys=False)
    prefix, chunk = ("latents", CHUNK_SHAPES) if refine is None else ("refined", 1)
    cache_dir = Path(cache_dir)
    final = cache_dir / f"{prefix}-{key}.npy"
    token_shape = (config.n_tokens, config.vae.token_dim)
    if final.is_file():
        cached = _read_cached(final, (len(records), *token_shape))
        if cached is not None:
            return cached
    parts = cache_dir / f"{prefix}-{key}.parts"
    parts.mkdir(parents=True, exist_ok=True)
    model = load_frozen_pvae(vae_checkpoint, config)
    chunks = range(0, len(records), chunk)
    desc = "encode shapes" if refine is None else "refine shapes"
    pieces = []
    for start in tqdm(chunks, desc=desc, unit="chunk" if refine is None else "shape", disable=not progress):
        part = parts / f"{start:06d}.npy"
        size = min(chunk, len(records) - start)
        latents = _read_cached(part, (size, *token_shape)) if part.is_file() else None
        if latents is None:
            if refine is None:  # encoder means (encode_tiles runs without gradients)
                latents = np.stack([encode_grid(model, r.sdf, config.resolution).numpy()
                                    for r in records[start : start + chunk]])
            else:
                latents = refined_shape_latents(model, records[start].sdf, config, refine, start)[None]
            # float32 whatever the model computed in, or the next read would refuse the file as the wrong dtype
            latents = np.asarray(latents, np.float32)
            _atomic_save(part, latents)
        pieces.append(latents)
    latents = np.concatenate(pieces)
    _atomic_save(final, latents)
    for start in chunks:
        (parts / f"{start:06d}.npy").unlink()
    parts.rmdir()
    return latents


def _read_cached(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    """The float32 array of ``shape`` in a cache file, or None (said on stderr) when the file is unreadable or holds
    anything else: a cache can always be computed again, so a damaged file (truncated by a full disk, overwritten,
    emptied) costs the time to recompute it, not the run."""
    try:
        loaded = np.load(path, allow_pickle=False)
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
