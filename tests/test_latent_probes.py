"""Latent probes: against brute-force formulas, an analytic decoder whose tiles are exact distance fields, and
the seeds that make them reproducible."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from completion_helpers import small_completer
from poclab.errors import PoclabError, ResolutionError
from poclab.evaluate import latent_probes


@pytest.fixture(scope="module")
def pvae():
    return small_completer().pvae


@pytest.fixture(scope="module")
def codes(pvae):
    generator = torch.Generator().manual_seed(5)
    return torch.randn(3, 8, pvae.config.token_dim, generator=generator)  # [S, T, D]


class PlaneDecoder:
    """A stand-in P-VAE whose token z decodes to the plane SDF f(x, y, z) = x - z[0] on the tile's samples (an exact
    distance field, eikonal error 0), and whose encoder reads z[0] back off the tile."""

    def __init__(self, tile_size: int = 8, token_dim: int = 4):
        self.config = SimpleNamespace(tile_size=tile_size, token_dim=token_dim, clamp=None)
        p = tile_size
        self.x = torch.from_numpy((np.arange(p) + 0.5) / p - 0.5).float().reshape(p, 1, 1).expand(p, p, p)

    def decode_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.x[None] - tokens[:, :1, None, None]  # [T, p, p, p]

    def encode_tiles(self, tiles) -> torch.Tensor:
        tiles = torch.as_tensor(tiles)
        offset = self.x[0, 0, 0] - tiles[:, 0, 0, 0]
        return torch.nn.functional.pad(offset[:, None], (0, self.config.token_dim - 1))

    def clip(self, tiles: torch.Tensor) -> torch.Tensor:
        return tiles


def test_tile_l1_of_planes_is_their_offset():
    decoder = PlaneDecoder()
    tokens = torch.zeros(3, 4)
    tokens[:, 0] = torch.tensor([0.0, 0.1, -0.2])
    tiles = decoder.decode_tokens(torch.zeros(3, 4))  # the plane through the middle, for every tile
    assert latent_probes.tile_l1(decoder, tokens, tiles).numpy() == pytest.approx([0.0, 0.1, 0.2], abs=1e-6)


def test_token_statistics_match_the_gaussian_formulas(pvae, codes):
    tiles = pvae.decode_tokens(codes[0])
    stats = latent_probes.token_statistics(pvae, tiles)
    pvae.eval()
    with torch.no_grad():
        posterior = pvae.encode(tiles[:, None])
    mean, var = posterior.mean.double(), posterior.std.double() ** 2
    kl = 0.5 * (mean**2 + var - 1.0 - torch.log(var)).flatten(1).sum(dim=1)  # per tile, summed over D
    assert stats["kl per tile"] == pytest.approx(float(kl.mean()), rel=1e-5)
    assert stats["rms"] == pytest.approx(float(mean.pow(2).mean().sqrt()), rel=1e-5)
    tokens = pvae.encode_tiles(tiles)
    assert stats["rms"] == pytest.approx(float(tokens.pow(2).mean().sqrt()), rel=1e-5)  # the codes themselves


def test_an_exact_distance_field_scores_zero_eikonal_error_and_a_perfect_round_trip():
    decoder = PlaneDecoder()
    tokens = torch.tensor([[0.1, 0, 0, 0], [-0.2, 0, 0, 0], [0.9, 0, 0, 0], [-3.0, 0, 0, 0]])
    scores = latent_probes.decoded_scores(decoder, tokens)
    assert scores["eikonal"] == pytest.approx(0.0, abs=1e-6)
    assert scores["surface tiles"] == 0.5  # the planes at 0.1 and -0.2 cross the tile; 0.9 and -3 do not
    assert scores["round trip"] == pytest.approx(0.0, abs=1e-6)
    quick = latent_probes.decoded_scores(decoder, tokens, roundtrip=False)
    assert "round trip" not in quick and quick == {k: v for k, v in scores.items() if k != "round trip"}


def test_perturbation_is_scaled_by_the_codes_rms_and_seeded():
    decoder = PlaneDecoder()
    tokens = torch.full((64, 4), 0.2)
    tokens[:, 0] = torch.linspace(-0.3, 0.3, 64)
    rms = float(tokens.pow(2).mean().sqrt())
    noise = torch.randn(tokens.shape, generator=torch.Generator().manual_seed(7))
    probe = latent_probes.perturbed_decoding(decoder, tokens, 0.5, seed=7)
    # a plane shifted by n[0] changes every sample by |n[0]|: the mean change is the mean |noise| of entry 0
    assert probe["change"] == pytest.approx(float((0.5 * rms * noise[:, 0]).abs().mean()), rel=1e-5)
    assert probe == latent_probes.perturbed_decoding(decoder, tokens, 0.5, seed=7)
    assert probe["change"] != latent_probes.perturbed_decoding(decoder, tokens, 0.5, seed=8)["change"]
    assert latent_probes.perturbed_decoding(decoder, tokens, 0.0, seed=7)["change"] == 0.0


def test_perturbation_of_zero_changes_nothing_and_more_noise_changes_more(pvae, codes):
    clean = latent_probes.decoded_scores(pvae, codes[0])
    still = latent_probes.perturbed_decoding(pvae, codes[0], 0.0)
    assert still["change"] == 0.0
    assert still["eikonal"] == clean["eikonal"] or np.isnan(clean["eikonal"])
    small, large = (latent_probes.perturbed_decoding(pvae, codes[0], s, seed=1)["change"] for s in (0.1, 2.0))
    assert 0 < small < large
    with pytest.raises(PoclabError, match="relative_sigma"):
        latent_probes.perturbed_decoding(pvae, codes[0], -1.0)


def test_averaged_codes_decode_the_mean_code():
    decoder = PlaneDecoder()
    sets = torch.zeros(2, 3, 4)
    sets[0, :, 0], sets[1, :, 0] = torch.tensor([0.2, -0.4, 2.0]), torch.tensor([-0.2, 0.0, 2.0])
    averaged = latent_probes.averaged_code_decoding(decoder, sets)
    mean = latent_probes.decoded_scores(decoder, torch.tensor([[0.0, 0, 0, 0], [-0.2, 0, 0, 0], [2.0, 0, 0, 0]]))
    assert averaged == pytest.approx(mean)
    assert averaged["surface tiles"] == pytest.approx(2 / 3)
    with pytest.raises(ResolutionError, match="at least 2 shapes"):
        latent_probes.averaged_code_decoding(decoder, sets[:1])


def test_prior_draws_are_seeded(pvae):
    first = latent_probes.prior_decoding(pvae, 16, seed=3)
    assert first == latent_probes.prior_decoding(pvae, 16, seed=3)
    assert first != latent_probes.prior_decoding(pvae, 16, seed=4)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(PoclabError, match="positive integer"):
            latent_probes.prior_decoding(pvae, bad)


def test_tokens_of_the_wrong_shape_get_a_clear_error(pvae):
    with pytest.raises(ResolutionError, match=r"tokens must have shape \[T, "):
        latent_probes.decoded_scores(pvae, torch.zeros(4, pvae.config.token_dim + 1))
