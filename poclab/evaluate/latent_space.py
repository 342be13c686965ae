"""Walks through the P-VAE's latent space, and measurements of how well the decoder behaves along them.

Why it matters (paper section 3.1): the SLT predicts tokens, and a predicted token is never exactly the code of a
training tile. The P-VAE's KL term pulls the codes of all tiles towards one smooth Gaussian cloud, so that tokens
*between* codes still decode into plausible SDF tiles. An autoencoder trained without it (``--kl-weight 0``) may
reconstruct its training tiles as well but leaves gaps between them. These functions make that measurable:

- :func:`interpolate_tokens` draws the straight line between two codes (of one tile or of a whole shape);
- :func:`decode_path` decodes every point of such a path;
- :func:`path_smoothness` scores a path of decoded SDFs: how far each is from being a distance field (the
  *eikonal error*, ``| |grad f| - 1 |`` near the surface, which is 0 for an exact SDF), and how evenly the decoded
  values change from one point to the next (a path that stalls and then jumps has *unevenness* well above 1);
- :func:`roundtrip_error` asks the encoder whether a decoded point looks like data: decode, encode again, decode
  again, and compare (codes off the data manifold come back changed);
- :func:`blend_grids` is the baseline without any latent space: blend the two SDFs themselves;
  :func:`path_summary` turns the scores of a path into one row of a table;
- :func:`shape_path_scores` does all of it for the path between two whole shapes, so that many pairs can be
  averaged (one pair is an anecdote, not a measurement).

Conventions: tokens are [..., D] (D = C * 8, :func:`~poclab.models.pvae.tokens_from_latents`); a path is [K, T, D]
for K points on the way and T tiles (T = 1 for a single tile). Decoded tiles are tile-normalized (cube units divided
by the tile side 2p/N, where one voxel is 1/p; ``docs/conventions.md``); decoded grids are (N, N, N) in cube units
(one voxel is 2/N). Both are distance fields in their own units, so the eikonal error is meaningful in either.

The P-VAE was trained on targets clipped to ``+-clamp`` (tile-normalized units): away from the surface its decoded
values are flat on purpose. Gradients are therefore only judged inside :func:`surface_band`, half the clamp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from poclab.errors import PoclabError, ResolutionError, SDFError
from poclab.models.config import PVAEConfig
from poclab.models.grid_codes import decode_grid, grid_from_tiles
from poclab.models.pvae import PVAE
from poclab.complete.refine import shape_tiles


@dataclass(frozen=True)
class PathSmoothness:
    """Scores of a path of K decoded SDFs (see the module docstring).

    Attributes:
        fractions: (K,) position of each point on the path, 0 (start) to 1 (end).
        eikonal: (K,) mean ``| |grad f| - 1 |`` over the samples within the surface band of each point
            (NaN where a point has no sample in the band); 0 for an exact SDF, dimensionless.
        step_changes: (K-1,) mean absolute change of the values between consecutive points, in the values' units.
    """

    fractions: np.ndarray
    eikonal: np.ndarray
    step_changes: np.ndarray

    @property
    def inner_eikonal(self) -> float:
        """Mean eikonal error of the points strictly between the two ends (what the interpolation adds)."""
        return _nanmean(self.eikonal[1:-1])

    @property
    def end_eikonal(self) -> float:
        """Mean eikonal error of the two ends (the decoder's error on the codes it was trained on)."""
        return _nanmean(self.eikonal[[0, -1]])

    @property
    def unevenness(self) -> float:
        """Largest step over the mean step: 1 for a path that changes at a constant speed, K-1 for a single jump."""
        mean = float(self.step_changes.mean())
        return float(self.step_changes.max() / mean) if mean > 0 else 1.0


def path_fractions(count: int) -> np.ndarray:
    """(count,) evenly spaced positions 0, 1/(count-1), ..., 1 along a path; ``count`` >= 2."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 2:
        raise PoclabError(f"a path needs at least 2 points (its two ends), got {count!r}")
    return np.linspace(0.0, 1.0, int(count))


def interpolate_tokens(start: torch.Tensor, end: torch.Tensor, count: int = 9) -> torch.Tensor:
    """Points on the straight line from ``start`` to ``end`` (tokens of the same shape [..., D]).

    -> [count, ...] float32: point k is ``(1 - s) * start + s * end`` with ``s = path_fractions(count)[k]``, so the
    first and last points are the ends exactly.
    """
    start, end = torch.as_tensor(start, dtype=torch.float32), torch.as_tensor(end, dtype=torch.float32)
    if start.shape != end.shape or start.ndim == 0:
        raise ResolutionError(
            f"both ends of a path must be tokens of the same shape, got {tuple(start.shape)} and {tuple(end.shape)}"
        )
    s = torch.from_numpy(path_fractions(count)).float().reshape(-1, *([1] * start.ndim))
    path = (1.0 - s) * start + s * end
    path[0], path[-1] = start, end  # exact ends, free of rounding in (1 - s)
    return path


def decode_path(pvae: PVAE, path: torch.Tensor, resolution: int | None = None) -> np.ndarray:
    """Decode every point of a path [K, T, D].

    -> [K, N, N, N] float32 grids in cube units when ``resolution`` N is given (T must be (N/p)^3, token order),
    else [K, T, p, p, p] float32 tile-normalized tiles. Runs in eval mode without gradients.
    """
    path = torch.as_tensor(path, dtype=torch.float32)
    if path.ndim != 3 or path.shape[-1] != pvae.config.token_dim:
        raise ResolutionError(
            f"a path of tokens must have shape [K, T, {pvae.config.token_dim}] for this P-VAE, got {tuple(path.shape)}"
        )
    if resolution is None:
        return np.stack([pvae.decode_tokens(tokens).numpy() for tokens in path])
    expected = (int(resolution) // pvae.config.tile_size) ** 3
    if path.shape[1] != expected:
        raise ResolutionError(f"a {resolution}^3 grid has {expected} tiles, but the path has {path.shape[1]} tokens")
    return np.stack([decode_grid(pvae, tokens, int(resolution)) for tokens in path])


def clip_limit(config: PVAEConfig, resolution: int | None = None) -> float:
    """The P-VAE's clamp (the largest distance it reproduces; inf without a clamp), tile-normalized or, when
    ``resolution`` N is given, in cube units (times the tile side 2p/N)."""
    limit = float(config.clamp) if config.clamp is not None else float("inf")
    return limit if resolution is None else limit * 2.0 * config.tile_size / int(resolution)


def surface_band(config: PVAEConfig, resolution: int | None = None) -> float:
    """Half-width of the band around the surface where the decoded values are distances: half the clamp.

    In tile-normalized units, or in cube units (times the tile side 2p/N) when ``resolution`` N is given. Without a
    clamp the decoder was trained on every value; the band is then 1 (a tile's side, tile-normalized).
    """
    band = 0.5 * config.clamp if config.clamp is not None else 1.0
    return band if resolution is None else band * 2.0 * config.tile_size / int(resolution)


def blend_grids(start: np.ndarray, end: np.ndarray, count: int = 9, limit: float | None = None) -> np.ndarray:
    """The baseline path without a latent space: [count, ...] blends ``(1 - s) * start + s * end`` of two SDFs.

    ``limit`` clips the blends to ``+-limit`` (e.g. :func:`clip_limit`), so that they compare with decoded SDFs,
    which are flat beyond the clamp. A blend of two SDFs is in general not an SDF itself.
    """
    start, end = np.asarray(start, dtype=np.float32), np.asarray(end, dtype=np.float32)
    if start.shape != end.shape:
        raise ResolutionError(f"both SDFs must have the same shape, got {start.shape} and {end.shape}")
    s = path_fractions(count).astype(np.float32).reshape(-1, *([1] * start.ndim))
    path = (1.0 - s) * start + s * end
    return path if limit is None else np.clip(path, -limit, limit)


def gradient_norm(values: np.ndarray, spacing: float) -> np.ndarray:
    """``|grad f|`` of a sampled 3D field (..., n, n, n) with sample ``spacing`` (central differences inside,
    one-sided at the border, as :func:`numpy.gradient`); same shape, in units of values per unit of spacing."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim < 3 or min(values.shape[-3:]) < 2:
        raise ResolutionError(f"need a 3D grid of at least 2 samples per axis, got shape {values.shape}")
    if not spacing > 0:
        raise ResolutionError(f"the sample spacing must be positive, got {spacing!r}")
    grads = np.gradient(values, spacing, axis=(-3, -2, -1))
    return np.sqrt(sum(g * g for g in grads))


def eikonal_error(values: np.ndarray, spacing: float, band: float) -> float:
    """Mean ``| |grad f| - 1 |`` over the samples with ``|f| < band`` (NaN if none); 0 for an exact SDF.

    ``values`` (..., n, n, n) are one grid or a batch of tiles; ``spacing`` and ``band`` are in the values' units.
    """
    values = np.asarray(values, dtype=np.float64)
    if not np.isfinite(values).all():
        raise SDFError("the SDF holds NaN or infinite values; decode it again from finite tokens")
    near = np.abs(values) < band
    if not near.any():
        return float("nan")
    return float(np.abs(gradient_norm(values, spacing)[near] - 1.0).mean())


def path_smoothness(values: np.ndarray, spacing: float, band: float) -> PathSmoothness:
    """Score a path of K decoded SDFs ``values`` [K, ...] (K >= 2; each a grid or tiles, see :func:`eikonal_error`).

    ``spacing`` is the sample spacing (1/p for tile-normalized tiles, 2/N for cube-unit grids) and ``band`` the
    surface band (:func:`surface_band`), both in the values' units.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim < 4 or len(values) < 2:
        raise ResolutionError(f"a path of SDFs must have shape [K >= 2, ..., n, n, n], got {values.shape}")
    eikonal = np.array([eikonal_error(point, spacing, band) for point in values])
    steps = np.abs(np.diff(values, axis=0)).reshape(len(values) - 1, -1).mean(axis=1)
    return PathSmoothness(path_fractions(len(values)), eikonal, steps)


def roundtrip_error(pvae: PVAE, path: torch.Tensor, decoded: np.ndarray | None = None) -> np.ndarray:
    """(K,) mean ``|D(E(D(z))) - clip(D(z))|`` per point of a path [K, T, D], tile-normalized units.

    Decoding a point, encoding the result (posterior mean) and decoding again changes little where the decoder's
    output looks like the data the encoder was trained on, and a lot where it does not. The comparison is with the
    clipped decoding (:meth:`~poclab.models.pvae.PVAE.clip`), the target the P-VAE was trained to reproduce.
    ``decoded`` [K, T, p, p, p] is ``decode_path(pvae, path)`` when the caller has it already. Eval mode, no
    gradients.
    """
    path = torch.as_tensor(path, dtype=torch.float32)
    decoded = decode_path(pvae, path) if decoded is None else decoded  # [K, T, p, p, p]
    errors = []
    for tiles in decoded:
        again = pvae.decode_tokens(pvae.encode_tiles(tiles)).numpy()
        errors.append(float(np.abs(again - pvae.clip(torch.from_numpy(tiles)).numpy()).mean()))
    return np.asarray(errors)


def path_summary(smoothness: PathSmoothness, roundtrip: np.ndarray | None = None) -> dict[str, float | None]:
    """The scores of a path as one table row: eikonal error at the ends and between them, unevenness, and the
    round-trip error at the ends and between them (None without ``roundtrip``, e.g. for a blend of SDFs)."""
    row: dict[str, float | None] = {
        "eikonal ends": smoothness.end_eikonal,
        "eikonal between": smoothness.inner_eikonal,
        "unevenness": smoothness.unevenness,
        "round trip ends": None,
        "round trip between": None,
    }
    if roundtrip is not None:
        roundtrip = np.asarray(roundtrip, dtype=np.float64)
        row["round trip ends"] = float(roundtrip[[0, -1]].mean())
        row["round trip between"] = float(roundtrip[1:-1].mean())
    return row


def shape_path_scores(
    pvae: PVAE, start: np.ndarray, end: np.ndarray, count: int = 7, roundtrip: bool = True
) -> dict[str, float | None]:
    """The :func:`path_summary` row of the straight latent path between two whole shapes, plus ``eikonal added``.

    ``start`` and ``end`` are (N, N, N) SDF grids in cube units; every tile of each is encoded (posterior means),
    ``count`` points are decoded along the line between the two codes, and ``eikonal added`` is the eikonal error
    between the ends minus the one at the ends: what the path adds to the decoder's own error on real codes.
    ``roundtrip=False`` leaves the round trip out (None), which saves two thirds of the P-VAE passes.
    """
    n = int(np.asarray(start).shape[0])
    codes = [pvae.encode_tiles(shape_tiles(pvae, sdf, n)) for sdf in (start, end)]  # 2 x [T, D]
    path = interpolate_tokens(codes[0], codes[1], count)  # [count, T, D]
    tiles = decode_path(pvae, path)  # [count, T, p, p, p], each point decoded once for both scores
    grids = np.stack([grid_from_tiles(point, n) for point in tiles])
    scores = path_smoothness(grids, 2.0 / n, surface_band(pvae.config, n))
    row = path_summary(scores, roundtrip_error(pvae, path, decoded=tiles) if roundtrip else None)
    row["eikonal added"] = scores.inner_eikonal - scores.end_eikonal
    return row


def crossing_tiles(tiles: np.ndarray) -> np.ndarray:
    """(T,) bool: which tiles [T, p, p, p] hold a piece of the surface (values of both signs)."""
    flat = np.asarray(tiles).reshape(len(tiles), -1)
    return (flat.min(axis=1) < 0) & (flat.max(axis=1) > 0)


def surface_samples(tiles: np.ndarray, band: float) -> np.ndarray:
    """(T,) int: how many samples of each tile [T, p, p, p] lie within ``band`` of the surface (``|f| < band``),
    a measure of how much surface a tile holds (e.g. to pick the most telling tile of a shape)."""
    return (np.abs(np.asarray(tiles)) < band).reshape(len(tiles), -1).sum(axis=1)


def _nanmean(values: np.ndarray) -> float:
    """Mean of the finite entries; NaN (without numpy's empty-slice warning) when there are none."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if len(finite) else float("nan")
