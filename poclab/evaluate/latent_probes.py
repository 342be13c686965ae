"""Probes of the P-VAE's latent space away from the codes of real tiles: what the KL term is meant to make safe.

:mod:`poclab.evaluate.latent_space` walks straight lines between two codes. The SLT's outputs are off the codes in
other ways too: it regresses the *mean* of the completions the given tiles allow (an average of codes), and it is
never exact (a code plus an error). These probes decode such points and score them like the paths:

- :func:`token_statistics`: the size of the codes and of the posterior (what the KL term acts on directly);
- :func:`tile_l1`: how far the decoding of codes is from the tiles they encode;
- :func:`perturbed_decoding`: decode codes plus Gaussian noise whose size is a fraction of the codes' own RMS, so
  that latent spaces of different scales are compared at the same *relative* distance from their codes;
- :func:`averaged_code_decoding`: decode the average of the codes of the same tile position in several shapes,
  the kind of point a regression predicts where the given tiles leave the shape open;
- :func:`prior_decoding`: decode draws from the standard normal, the prior the KL term pulls the codes towards.

Conventions as in :mod:`poclab.evaluate.latent_space`: tokens are [T, D]; decoded tiles are tile-normalized
[T, p, p, p] (one voxel is 1/p); the eikonal error is judged within the surface band (half the clamp) and is 0 for
an exact distance field. Every random draw takes a seed. Eval mode, no gradients.
"""

from __future__ import annotations

import numpy as np
import torch

from poclab.errors import PoclabError, ResolutionError
from poclab.evaluate.latent_space import crossing_tiles, eikonal_error, roundtrip_error, surface_band
from poclab.models.pvae import PVAE, eval_mode


def token_statistics(pvae: PVAE, tiles: torch.Tensor) -> dict[str, float]:
    """The posterior of tiles [T, p, p, p] (tile-normalized): ``rms`` of the means' entries, ``posterior std``
    (mean over entries), and ``kl per tile`` (nats, summed over a token's D entries, mean over tiles)."""
    with eval_mode(pvae), torch.no_grad():  # BatchNorm with its running statistics, as at inference
        posterior = pvae.encode(torch.as_tensor(tiles, dtype=torch.float32)[:, None])
    return {
        "rms": float(posterior.mean.pow(2).mean().sqrt()),
        "posterior std": float(posterior.std.mean()),
        "kl per tile": float(posterior.kl().mean()),
    }


def tile_l1(pvae: PVAE, tokens: torch.Tensor, tiles: torch.Tensor) -> torch.Tensor:
    """Per tile, the mean absolute difference between the decoding of tokens [T, D] and tiles [T, p, p, p]
    (tile-normalized, clipped to the P-VAE's clamp as its decoder's output is) -> [T]: the reconstruction error
    that the P-VAE's own loss charges."""
    with torch.no_grad():
        decoded = pvae.decode_tokens(torch.as_tensor(tokens, dtype=torch.float32))  # [T, p, p, p]
        return (decoded - pvae.clip(torch.as_tensor(tiles, dtype=torch.float32))).abs().mean(dim=(1, 2, 3))


def decoded_scores(pvae: PVAE, tokens: torch.Tensor, reference: np.ndarray | None = None,
                   roundtrip: bool = True) -> dict[str, float]:
    """Decode tokens [T, D] and score the tiles: ``eikonal`` (within the surface band), ``surface tiles`` (the
    fraction of tiles that hold a surface), ``round trip`` (:func:`~poclab.evaluate.latent_space.roundtrip_error`;
    left out with ``roundtrip=False``, which saves two of the three P-VAE passes) and, given ``reference`` tiles
    [T, p, p, p], ``change``: the mean absolute difference from them."""
    tokens = torch.as_tensor(tokens, dtype=torch.float32)
    if tokens.ndim != 2 or tokens.shape[-1] != pvae.config.token_dim:
        raise ResolutionError(f"tokens must have shape [T, {pvae.config.token_dim}], got {tuple(tokens.shape)}")
    decoded = pvae.decode_tokens(tokens).numpy()  # [T, p, p, p]
    p = pvae.config.tile_size
    scores = {
        "eikonal": eikonal_error(decoded, 1.0 / p, surface_band(pvae.config)),
        "surface tiles": float(crossing_tiles(decoded).mean()),
    }
    if roundtrip:
        scores["round trip"] = float(roundtrip_error(pvae, tokens[None], decoded=decoded[None])[0])
    if reference is not None:
        scores["change"] = float(np.abs(decoded - np.asarray(reference)).mean())
    return scores


def perturbed_decoding(pvae: PVAE, tokens: torch.Tensor, relative_sigma: float, seed: int = 0,
                       roundtrip: bool = True) -> dict[str, float]:
    """:func:`decoded_scores` of ``tokens + n``, n ~ N(0, (relative_sigma * rms)^2) per entry, where ``rms`` is the
    RMS of ``tokens``' entries; ``change`` is measured against the decoding of ``tokens`` themselves.

    Scaling the noise by the codes' own size compares latent spaces of different scales fairly: a plain
    autoencoder's codes are several times larger than a VAE's, so noise of one absolute size would favour it.
    """
    if not relative_sigma >= 0:
        raise PoclabError(f"relative_sigma must be >= 0, got {relative_sigma!r}")
    tokens = torch.as_tensor(tokens, dtype=torch.float32)
    rms = tokens.pow(2).mean().sqrt()
    noise = torch.randn(tokens.shape, generator=torch.Generator().manual_seed(int(seed)))
    clean = pvae.decode_tokens(tokens).numpy()
    return decoded_scores(pvae, tokens + relative_sigma * rms * noise, reference=clean, roundtrip=roundtrip)


def averaged_code_decoding(pvae: PVAE, token_sets: torch.Tensor) -> dict[str, float]:
    """:func:`decoded_scores` of the average over S shapes of their codes [S, T, D] at each tile position: T
    points between codes, as a regression predicts where several completions are possible."""
    token_sets = torch.as_tensor(token_sets, dtype=torch.float32)
    if token_sets.ndim != 3 or len(token_sets) < 2:
        raise ResolutionError(f"need the codes of at least 2 shapes as [S, T, D], got {tuple(token_sets.shape)}")
    return decoded_scores(pvae, token_sets.mean(dim=0))


def prior_decoding(pvae: PVAE, count: int, seed: int = 0, roundtrip: bool = True) -> dict[str, float]:
    """:func:`decoded_scores` of ``count`` tokens drawn from the standard normal N(0, I) (the VAE's prior)."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise PoclabError(f"count must be a positive integer, got {count!r}")
    draws = torch.randn(int(count), pvae.config.token_dim, generator=torch.Generator().manual_seed(int(seed)))
    return decoded_scores(pvae, draws, roundtrip=roundtrip)
