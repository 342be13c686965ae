"""The Patch-VAE: a residual 3D-conv autoencoder from an SDF tile [B, 1, p, p, p] to a latent [B, C, 2, 2, 2].

Architecture (paper appendix D, Tables 10-13, read as the regular pattern of those tables, whose typos it leaves
out; what poclab changes is in ``docs/differences.md``):

- Encoder: one stage per resolution p, p/2, ..., 2. A stage is ``config.blocks_per_stage`` ConvBlocks (four in the
  paper's Table 12; Conv3d k3 s1 p1, BatchNorm3d, ReLU) whose output is added to the stage input (broadcast for the
  one-channel SDF, a 1x1 conv where channel counts change). Between stages a Downsample adds MaxPool(2) and a
  stride-2 Conv3d of the same tensor. A final 1x1 conv gives 2C channels at 2^3: the mean and the log-variance of the
  posterior.
- Decoder: one DecoderLayer per doubling, each the sum of a stride-2 ConvTranspose3d branch and a
  Conv3d + BatchNorm3d + trilinear-upsample branch, then ReLU; a final 1x1 conv to one channel.

The four last fields of :class:`~poclab.models.config.PVAEConfig` switch to the network of the authors' public
code instead (``AUTHORS_PVAE``: a max-pool of kernel 3, the transposed branch fed by the conv + BatchNorm output, no
BatchNorm in the last decoder layer, latents read position by position), so that their weights run here.

Input values are tile SDFs divided by the tile side (``docs/conventions.md``), clipped to +-``config.clamp`` by
:meth:`PVAE.clip` (the training loop clips its targets with the same method).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from poclab.errors import ResolutionError
from poclab.models.config import LATENT_SIZE, PVAEConfig
from poclab.models.distributions import DiagonalGaussian


class ConvBlock(nn.Sequential):
    """Conv3d(k3, s1, p1) -> BatchNorm3d -> ReLU; keeps the spatial size."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        # no conv bias: the BatchNorm that follows has its own shift
        super().__init__(
            nn.Conv3d(in_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )


class EncoderStage(nn.Module):
    """``blocks`` ConvBlocks plus a skip connection: [B, c_in, d^3] -> [B, c_out, d^3]."""

    def __init__(self, in_channels: int, out_channels: int, blocks: int) -> None:
        super().__init__()
        self.blocks = nn.Sequential(
            ConvBlock(in_channels, out_channels), *(ConvBlock(out_channels, out_channels) for _ in range(blocks - 1))
        )
        # the one-channel SDF is broadcast onto every channel (the paper's "Add-1 ... broadcasting")
        self.skip = nn.Identity() if in_channels in (1, out_channels) else nn.Conv3d(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(x) + self.skip(x)


class Downsample(nn.Module):
    """MaxPool(k, stride 2) + stride-2 Conv3d of the same input: [B, c, d^3] -> [B, c, (d/2)^3].

    ``pool_kernel`` 2 is poclab's pool; 3 (padding 1, the padding acting as -inf) is the authors' code's.
    """

    def __init__(self, channels: int, pool_kernel: int = 2) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, channels, 3, stride=2, padding=1)
        self.pool_kernel = pool_kernel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = self.pool_kernel
        return F.max_pool3d(x, k, stride=2, padding=(k - 1) // 2) + self.conv(x)


class DecoderLayer(nn.Module):
    """ConvTranspose3d(s2) + (Conv3d, BatchNorm3d, trilinear x2), added, ReLU: [B, c_in, d^3] -> [B, c_out, (2d)^3].

    ``transposed_input="conv"`` feeds the transposed convolution the conv + BatchNorm output (c_out -> c_out) instead
    of the layer input, and ``norm=False`` drops the BatchNorm (the conv then has a bias): the authors' variant.
    """

    def __init__(self, in_channels: int, out_channels: int, transposed_input: str = "input", norm: bool = True) -> None:
        super().__init__()
        self.reads_conv = transposed_input == "conv"
        # kernel 3, stride 2, padding 1: output (d-1)*2 - 2 + 3 + output_padding = 2d needs output_padding 1 (the
        # paper's Table 11 says "output padding 2", which would give 2d + 1, not the table's own output size 2d)
        self.transposed = nn.ConvTranspose3d(out_channels if self.reads_conv else in_channels, out_channels, 3,
                                             stride=2, padding=1, output_padding=1)
        self.conv = nn.Conv3d(in_channels, out_channels, 3, padding=1, bias=not norm)
        self.norm = nn.BatchNorm3d(out_channels) if norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(self.conv(x))  # [B, c_out, d^3]
        side = F.interpolate(h, scale_factor=2, mode="trilinear", align_corners=False)
        return F.relu(self.transposed(h if self.reads_conv else x) + side)


class Encoder(nn.Module):
    """[B, 1, p, p, p] -> [B, 2C, 2, 2, 2] (mean and log-variance stacked on the channel axis)."""

    def __init__(self, config: PVAEConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = 1
        for stage, channels in enumerate(config.encoder_channels):
            if stage > 0:
                layers.append(Downsample(in_channels, config.pool_kernel))
            layers.append(EncoderStage(in_channels, channels, config.blocks_per_stage))
            in_channels = channels
        layers.append(nn.Conv3d(in_channels, 2 * config.latent_channels, 1))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class Decoder(nn.Module):
    """[B, C, 2, 2, 2] -> [B, 1, p, p, p]."""

    def __init__(self, config: PVAEConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = config.latent_channels
        for index, channels in enumerate(config.decoder_channels):
            last = index == len(config.decoder_channels) - 1
            layers.append(DecoderLayer(in_channels, channels, config.transposed_input,
                                       norm=config.last_decoder_norm or not last))
            in_channels = channels
        layers.append(nn.Conv3d(in_channels, 1, 1))
        self.layers = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.layers(z)


def _by_positions(latent: torch.Tensor) -> torch.Tensor:
    """[B, C, 2, 2, 2] -> [B, C, 2, 2, 2] whose flat entries are the input's position by position: entry
    ``p * C + c`` is channel c at position p (p = 4 i + 2 j + k), where the input's entry ``c * 8 + p`` was."""
    return latent.permute(0, 2, 3, 4, 1).reshape(latent.shape)


class PVAE(nn.Module):
    """Patch-VAE: ``encode`` gives a :class:`DiagonalGaussian` over [B, C, 2, 2, 2], ``decode`` gives tiles back."""

    def __init__(self, config: PVAEConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)

    def clip(self, tiles: torch.Tensor) -> torch.Tensor:
        """Clip tile-normalized SDF values to +-config.clamp (no-op when clamp is None)."""
        c = self.config.clamp
        return tiles if c is None else tiles.clamp(-c, c)

    def encode(self, x: torch.Tensor) -> DiagonalGaussian:
        """x [B, 1, p, p, p] (tile-normalized SDF) -> posterior with mean and logvar [B, C, 2, 2, 2]."""
        p = self.config.tile_size
        if x.ndim != 5 or tuple(x.shape[1:]) != (1, p, p, p):
            raise ResolutionError(f"P-VAE input must have shape [B, 1, {p}, {p}, {p}], got {tuple(x.shape)}")
        mean, logvar = self.encoder(self.clip(x)).chunk(2, dim=1)  # [B, C, 2, 2, 2] each
        if self.config.latent_layout == "positions":  # the authors' order: read position by position
            mean, logvar = (_by_positions(t) for t in (mean, logvar))
        return DiagonalGaussian(mean, logvar, self.config.logvar_range)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z [B, C, 2, 2, 2] -> reconstructed tiles [B, 1, p, p, p]."""
        return self.decoder(z)

    def for_inference(self) -> "PVAE":
        """Put this P-VAE in eval mode with its weights in the channels-last layout, in place, and return it.

        Same function, other memory order: oneDNN's 3D convolutions run faster on channels-last tensors on a CPU
        (``docs/performance.md``). Outputs differ from the default layout's by float32 rounding. :meth:`encode_tiles`
        and :meth:`decode_tokens` lay their batches out to match. Training keeps the default layout, so that runs
        replay the bits of earlier ones; the completer, which only infers, calls this.
        """
        return self.eval().to(memory_format=torch.channels_last_3d)

    @property
    def memory_format(self) -> torch.memory_format:
        """The layout of the weights: ``torch.channels_last_3d`` after :meth:`for_inference`, else contiguous."""
        weight = self.decoder.layers[0].conv.weight  # [c_out, c_in, 3, 3, 3], both channel counts > 1
        return torch.contiguous_format if weight.is_contiguous() else torch.channels_last_3d

    def forward(
        self, x: torch.Tensor, sample: bool = True, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, DiagonalGaussian]:
        """Encode, draw z (or take the mean when ``sample`` is False), decode: -> (recon [B, 1, p, p, p], posterior)."""
        posterior = self.encode(x)
        z = posterior.sample(generator) if sample else posterior.mode()
        return self.decode(z), posterior

    @torch.no_grad()
    def encode_tiles(
        self, tiles: np.ndarray | torch.Tensor, batch_size: int = 64, progress: bool = False
    ) -> torch.Tensor:
        """Inference: tiles [T, p, p, p] (numpy or torch) -> posterior means as tokens [T, C * 8], float32.

        Runs in eval mode (BatchNorm uses its running statistics) and restores the previous mode afterwards; the
        batches follow the weights' :attr:`memory_format`.
        """
        tiles = torch.as_tensor(np.asarray(tiles) if not torch.is_tensor(tiles) else tiles, dtype=torch.float32)
        device = next(self.parameters()).device
        means = []
        layout = self.memory_format
        with eval_mode(self):
            for start in tqdm(range(0, len(tiles), batch_size), desc="encode tiles", disable=not progress):
                batch = tiles[start : start + batch_size].to(device)[:, None]  # [b, 1, p, p, p]
                batch = batch.contiguous(memory_format=layout)
                means.append(tokens_from_latents(self.encode(batch).mode()))  # [b, C * 8]
        return torch.cat(means).cpu()

    @torch.no_grad()
    def decode_tokens(self, tokens: torch.Tensor, batch_size: int = 64, progress: bool = False) -> torch.Tensor:
        """Inference: tokens [T, C * 8] -> tiles [T, p, p, p], float32 on the CPU, in eval mode."""
        device = next(self.parameters()).device
        tiles = []
        layout = self.memory_format
        with eval_mode(self):
            for start in tqdm(range(0, len(tokens), batch_size), desc="decode tokens", disable=not progress):
                z = latents_from_tokens(tokens[start : start + batch_size].to(device), self.config.latent_channels)
                z = z.contiguous(memory_format=layout)  # [b, C, 2, 2, 2]
                tiles.append(self.decode(z)[:, 0])  # [b, p, p, p]
        return torch.cat(tiles).cpu().contiguous()


class eval_mode:
    """Context manager: put a module in eval mode and restore its previous mode on exit."""

    def __init__(self, module: nn.Module) -> None:
        self.module = module

    def __enter__(self) -> None:
        self.was_training = self.module.training
        self.module.eval()

    def __exit__(self, *exc) -> None:
        self.module.train(self.was_training)


def tokens_from_latents(latents: torch.Tensor) -> torch.Tensor:
    """[..., C, 2, 2, 2] -> [..., C * 8]: flatten each latent in (channel, x, y, z) order."""
    return latents.flatten(start_dim=-4)


def latents_from_tokens(tokens: torch.Tensor, latent_channels: int) -> torch.Tensor:
    """[..., C * 8] -> [..., C, 2, 2, 2]; the inverse of :func:`tokens_from_latents`."""
    s = LATENT_SIZE
    if tokens.shape[-1] != latent_channels * s**3:
        raise ResolutionError(f"tokens of {tokens.shape[-1]} numbers do not hold {latent_channels} x {s}^3 latents")
    return tokens.unflatten(-1, (latent_channels, s, s, s))


def pvae_loss(
    recon: torch.Tensor,
    target: torch.Tensor,
    posterior: DiagonalGaussian,
    kl_weight: float,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean L1 reconstruction error + kl_weight * mean (over the batch) KL; -> (loss, logs).

    ``weights`` (broadcastable to ``recon``, non-negative) turn the L1 term into the weighted mean
    sum(w |recon - target|) / sum(w), e.g. to favour voxels near the surface without changing the loss scale.
    ``target`` should already be clipped with :meth:`PVAE.clip`.

    This is the paper's loss (section 3.1: mean absolute error plus KL). The authors' code, following Stable
    Diffusion's autoencoder, also learns a log-variance s on the reconstruction term (L1 / exp(s) + s); we leave it
    out, so the KL weight acts on the plain L1 (with s = 0 the two agree; a learned s > 0 would shrink L1 against the
    KL).
    """
    error = (recon - target).abs()
    if weights is None:
        l1 = error.mean()
    else:
        weights = torch.broadcast_to(weights, error.shape)
        l1 = (error * weights).sum() / weights.sum().clamp_min(1e-12)
    kl = posterior.kl().mean()
    loss = l1 + kl_weight * kl
    return loss, {"loss": loss.item(), "l1": l1.item(), "kl": kl.item()}
