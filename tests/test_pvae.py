"""P-VAE: shapes of both presets, the posterior's KL, the loss, token layout, determinism and a small overfit."""

import numpy as np
import pytest
import torch

from poclab.errors import ResolutionError
from poclab.models.config import ModelConfig, PVAEConfig
from poclab.models.distributions import DiagonalGaussian
from poclab.models.pvae import PVAE, latents_from_tokens, pvae_loss, tokens_from_latents


# every code path of the presets (broadcast skip, 1x1 skips, downsampling, decoder layers) at a few channels
SMALL = PVAEConfig(tile_size=8, encoder_channels=(16, 16, 32), latent_channels=8, decoder_channels=(16, 16),
                   blocks_per_stage=2, clamp=0.5)


def n_params(module):
    return sum(p.numel() for p in module.parameters())


def sphere_tile(p, center, radius, side=0.5):
    """A p^3 tile of side ``side`` centred at the origin, SDF of a sphere, divided by the side (tile-normalized)."""
    c = (-1 + (2 * np.arange(p) + 1) / p) * side / 2
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    d = np.sqrt((x - center[0]) ** 2 + (y - center[1]) ** 2 + (z - center[2]) ** 2) - radius
    return (d / side).astype(np.float32)


def test_paper_preset_shapes():
    config = ModelConfig.preset("paper").vae
    torch.manual_seed(0)
    model = PVAE(config).eval()
    print(f"paper P-VAE parameters: {n_params(model):,} (encoder {n_params(model.encoder):,})")
    with torch.no_grad():
        posterior = model.encode(torch.randn(1, 1, 32, 32, 32))
        assert posterior.mean.shape == posterior.logvar.shape == (1, 512, 2, 2, 2)
        assert tokens_from_latents(posterior.mode()).shape == (1, 4096)
        assert model.decode(posterior.mode()).shape == (1, 1, 32, 32, 32)
    # 5 encoder stages of 4 ConvBlocks, 4 decoder layers
    convs = [m for m in model.encoder.modules() if isinstance(m, torch.nn.Conv3d) and m.kernel_size == (3, 3, 3)]
    assert len(convs) == 5 * 4 + 4  # ConvBlocks + stride-2 downsampling convs
    assert [c.out_channels for c in convs if c.stride == (1, 1, 1)][::4] == [32, 64, 128, 256, 512]


def test_tiny_preset_shapes_and_inference_helpers():
    config = ModelConfig.preset("tiny").vae
    torch.manual_seed(0)
    model = PVAE(config)
    print(f"tiny P-VAE parameters: {n_params(model):,}")
    recon, posterior = model(torch.randn(2, 1, 16, 16, 16))
    c = config.latent_channels
    assert recon.shape == (2, 1, 16, 16, 16) and posterior.mean.shape == (2, c, 2, 2, 2)
    tiles = np.random.default_rng(0).normal(size=(3, 16, 16, 16)).astype(np.float32)
    tokens = model.encode_tiles(tiles, batch_size=2)
    assert tokens.shape == (3, config.token_dim) and model.training  # mode restored
    model.eval()
    with torch.no_grad():  # the helper is the batched eval-mode mean
        expected = tokens_from_latents(model.encode(torch.from_numpy(tiles)[:, None]).mean)
        torch.testing.assert_close(tokens, expected)
        decoded = model.decode(latents_from_tokens(tokens, c))[:, 0]
        torch.testing.assert_close(model.decode_tokens(tokens, batch_size=4), decoded)
    with pytest.raises(ResolutionError, match=r"\[B, 1, 16, 16, 16\]"):
        model.encode(torch.zeros(2, 1, 32, 32, 32))


def test_for_inference_changes_the_layout_not_the_function():
    torch.manual_seed(0)
    model = PVAE(SMALL)
    reference = PVAE(SMALL)
    reference.load_state_dict(model.state_dict())
    reference.eval()
    assert model.memory_format == torch.contiguous_format  # training keeps the default layout
    assert model.for_inference() is model and not model.training
    assert model.memory_format == torch.channels_last_3d
    conv = model.encoder.layers[0].blocks[1][0]  # the first stage's second 3x3 conv, [16, 16, 3, 3, 3]
    assert not conv.weight.is_contiguous() and conv.weight.is_contiguous(memory_format=torch.channels_last_3d)
    rng = np.random.default_rng(1)
    tiles = np.stack([sphere_tile(8, rng.uniform(-0.1, 0.1, 3), r) for r in (0.1, 0.15, 0.2, 0.3, 0.35)])
    tokens = model.encode_tiles(tiles, batch_size=2)
    expected = reference.encode_tiles(tiles, batch_size=2)
    torch.testing.assert_close(tokens, expected, rtol=1e-5, atol=1e-5)
    decoded = model.decode_tokens(tokens, batch_size=3)
    assert decoded.is_contiguous()  # callers take .numpy() views of it
    torch.testing.assert_close(decoded, reference.decode_tokens(tokens, batch_size=3), rtol=1e-5, atol=1e-5)
    # the state dict holds the same values: a checkpoint written from either layout loads into the other
    for name, value in model.state_dict().items():
        torch.testing.assert_close(value, reference.state_dict()[name], rtol=0, atol=0)


def test_clip_uses_the_clamp():
    config = ModelConfig.preset("tiny").vae
    assert config.clamp == pytest.approx(4 / 16)
    x = torch.linspace(-2, 2, 101)
    assert PVAE(config).clip(x).abs().max() == pytest.approx(config.clamp)
    torch.testing.assert_close(PVAE(ModelConfig.preset("paper").vae).clip(x), x)


def test_kl_sums_over_all_non_batch_dims():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(4, 3, 2, 2, 2, generator=g)
    logvar = torch.randn(4, 3, 2, 2, 2, generator=g)
    kl = DiagonalGaussian(mean, logvar).kl()
    manual = torch.stack([0.5 * (m**2 + torch.exp(v) - 1 - v).sum() for m, v in zip(mean, logvar)])
    assert kl.shape == (4,)
    torch.testing.assert_close(kl, manual)
    library = torch.distributions.kl_divergence(
        torch.distributions.Normal(mean, torch.exp(0.5 * logvar)), torch.distributions.Normal(0.0, 1.0)
    ).sum(dim=(1, 2, 3, 4))
    torch.testing.assert_close(kl, library)
    assert torch.all(DiagonalGaussian(torch.zeros(2, 3, 2, 2, 2), torch.zeros(2, 3, 2, 2, 2)).kl() == 0)


def test_sample_mode_and_logvar_clamp():
    mean, logvar = torch.full((2, 1000), 1.5), torch.full((2, 1000), np.log(0.25))
    posterior = DiagonalGaussian(mean, logvar)
    a = posterior.sample(torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, posterior.sample(torch.Generator().manual_seed(3)))
    assert abs(a.mean() - 1.5) < 0.05 and abs(a.std() - 0.5) < 0.05
    assert torch.equal(posterior.mode(), mean)
    assert DiagonalGaussian(mean, torch.full((2, 1000), 100.0), (-30.0, 20.0)).logvar.max() == 20.0


def test_pvae_loss_against_manual():
    g = torch.Generator().manual_seed(1)
    recon, target = torch.randn(2, 1, 4, 4, 4, generator=g), torch.randn(2, 1, 4, 4, 4, generator=g)
    posterior = DiagonalGaussian(torch.randn(2, 3, 2, 2, 2, generator=g), torch.randn(2, 3, 2, 2, 2, generator=g))
    loss, logs = pvae_loss(recon, target, posterior, kl_weight=1e-3)
    manual = (recon - target).abs().mean() + 1e-3 * posterior.kl().mean()
    torch.testing.assert_close(loss, manual)
    assert logs["l1"] == pytest.approx((recon - target).abs().mean().item())
    ones, _ = pvae_loss(recon, target, posterior, 1e-3, weights=torch.full_like(recon, 7.0))
    torch.testing.assert_close(ones, manual)  # constant weights do not change the loss scale
    half = torch.zeros_like(recon)
    half[0] = 1
    weighted, _ = pvae_loss(recon, target, posterior, 0.0, weights=half)
    torch.testing.assert_close(weighted, (recon[0] - target[0]).abs().mean())


def test_token_layout_roundtrip():
    latents = torch.arange(2 * 5 * 3 * 8, dtype=torch.float32).reshape(2, 5, 3, 2, 2, 2)  # [B, T, C, 2, 2, 2]
    tokens = tokens_from_latents(latents)
    assert tokens.shape == (2, 5, 24)
    assert tokens[1, 4, 2 * 8 + 1 * 4 + 0 * 2 + 1] == latents[1, 4, 2, 1, 0, 1]  # channel-major, then x, y, z
    torch.testing.assert_close(latents_from_tokens(tokens, 3), latents)
    with pytest.raises(ResolutionError):
        latents_from_tokens(tokens, 4)


def test_determinism_under_seed():
    outputs = []
    for _ in range(2):
        torch.manual_seed(11)
        model = PVAE(SMALL)
        x = torch.randn(2, 1, 8, 8, 8)
        outputs.append(model(x, generator=torch.Generator().manual_seed(5))[0])
    torch.testing.assert_close(outputs[0], outputs[1], rtol=0, atol=0)


def test_config_validation():
    with pytest.raises(Exception, match="4 encoder stages"):
        PVAEConfig(tile_size=16, encoder_channels=(8, 16), latent_channels=8, decoder_channels=(8, 8, 8))
    with pytest.raises(Exception, match="power of two"):
        PVAEConfig(tile_size=12, encoder_channels=(8,), latent_channels=8, decoder_channels=())


def test_overfits_a_few_tiles():
    config = SMALL
    torch.manual_seed(0)
    model = PVAE(config)
    tiles = np.stack([sphere_tile(8, c, 0.15) for c in ([0, 0, 0], [0.1, -0.05, 0], [-0.1, 0.1, 0.05], [0, 0, 0.2])])
    x = torch.from_numpy(tiles)[:, None]
    target = model.clip(x)
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(60):
        recon, posterior = model(x, generator=torch.Generator().manual_seed(len(losses)))
        loss, logs = pvae_loss(recon, target, posterior, kl_weight=1e-6)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(logs["l1"])
    print(f"overfit L1: {losses[0]:.4f} -> {losses[-1]:.4f}")
    assert losses[-1] < losses[0] / 4
