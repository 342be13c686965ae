"""Frozen configurations of the P-VAE and the SDF-Latent-Transformer, with the named presets ``tiny`` and ``paper``.

``paper`` is the architecture of the paper (N = 128, p = 32, tokens of 512 x 2^3 = 4096 numbers, a 20-layer SLT of
width 2048) with the training hyperparameters of the paper and the authors' code. ``tiny`` keeps every code path
(same stages, same token layout, same 4 x 4 x 4 = 64 tokens) at N = 64, p = 16 with channel counts chosen so that
both models train on two CPU cores.

Units. The P-VAE sees tile SDFs divided by the tile's side length (SPEC section 4): a grid tile of a shape has side
``2p / N`` cube units, so one voxel is ``1/p`` in these normalized units. ``PVAEConfig.clamp`` clips values to
``[-clamp, clamp]`` (inputs and targets alike) so that the capacity goes to the few voxels around the surface; the
rest of a tile only has to carry the right sign. ``clamp=None`` leaves values as they are (the paper's behaviour).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from poclab.errors import ConfigError
from poclab.geometry.grid import check_resolution


LATENT_SIZE = 2  # every tile's latent is [C, 2, 2, 2], whatever the tile size


@dataclass(frozen=True)
class PVAEConfig:
    """The tile autoencoder (SPEC section 5).

    The encoder has one residual stage per resolution p, p/2, ..., 2 (so ``log2(p)`` stages, with
    ``encoder_channels[s]`` channels at stage s); the decoder has one DecoderLayer per doubling 2 -> 4 -> ... -> p
    (``log2(p) - 1`` layers, ``decoder_channels[l]`` output channels each), then a 1x1 conv to one channel.
    """

    tile_size: int
    encoder_channels: tuple[int, ...]
    latent_channels: int
    decoder_channels: tuple[int, ...]
    blocks_per_stage: int = 4
    logvar_range: tuple[float, float] = (-30.0, 20.0)
    clamp: float | None = None  # in tile-normalized units; one voxel is 1 / tile_size
    kl_weight: float = 1e-6
    lr: float = 1e-4
    batch_size: int = 128

    def __post_init__(self) -> None:
        p = self.tile_size
        if p < 4 or p & (p - 1):
            raise ConfigError(f"tile_size must be a power of two >= 4, got {p}")
        stages = int(math.log2(p))  # resolutions p, p/2, ..., 2
        if len(self.encoder_channels) != stages:
            raise ConfigError(
                f"a {p}^3 tile needs {stages} encoder stages ({p} down to 2), got {len(self.encoder_channels)} channels"
            )
        if len(self.decoder_channels) != stages - 1:
            raise ConfigError(f"a {p}^3 tile needs {stages - 1} decoder layers, got {len(self.decoder_channels)}")
        if self.clamp is not None and self.clamp <= 0:
            raise ConfigError(f"clamp must be positive or None, got {self.clamp}")

    @property
    def token_dim(self) -> int:
        """Numbers per token: latent_channels * 2 * 2 * 2."""
        return self.latent_channels * LATENT_SIZE**3


@dataclass(frozen=True)
class SLTConfig:
    """The SDF-Latent-Transformer (SPEC section 6) and its training hyperparameters.

    ``norm_first=True`` (pre-LayerNorm blocks): the residual stream is normalized only by the final LayerNorm,
    which is the pairing of GPT-2 / ViT / MAE; pre-norm stacks keep well-scaled gradients through deep stacks (the
    paper's 20 layers) and tolerate the warm-up-light schedules of a small CPU run.
    """

    token_dim: int
    tiles_per_axis: int = 4
    width: int = 2048
    heads: int = 16
    ff_dim: int = 2048
    layers: int = 20
    dropout: float = 0.1
    norm_first: bool = True
    # an extra input of the retrieved training shape's tokens (poclab.pipelines.retrieval_hint); not the paper's
    retrieval_hint: bool = False
    random_mask_ratio: float = 0.4  # probability that a tile is masked by the Random strategy
    lr: float = 1e-5
    betas: tuple[float, float] = (0.9, 0.99)
    weight_decay: float = 0.05
    warmup_steps: int = 1400
    steps: int = 120_000
    batch_size: int = 64

    def __post_init__(self) -> None:
        if self.width % self.heads:
            raise ConfigError(f"width {self.width} must be divisible by heads {self.heads}")

    @property
    def n_tokens(self) -> int:
        return self.tiles_per_axis**3

    ARCHITECTURE_FIELDS = ("token_dim", "tiles_per_axis", "width", "heads", "ff_dim", "layers", "norm_first")

    def architecture(self) -> dict[str, Any]:
        """The fields that shape the network's weights and function (not dropout or the training schedule).

        ``retrieval_hint`` is one of them only when set, so that every SLT without the hint input, including those
        saved before it existed, keeps the architecture it was saved with.
        """
        fields = {name: getattr(self, name) for name in self.ARCHITECTURE_FIELDS}
        if self.retrieval_hint:
            fields["retrieval_hint"] = True
        return fields


@dataclass(frozen=True)
class ModelConfig:
    """A complete model: grid resolution N, tile size p, the P-VAE and the SLT (whose token sizes must agree)."""

    name: str
    resolution: int
    tile_size: int
    vae: PVAEConfig
    slt: SLTConfig = field(repr=False)

    def __post_init__(self) -> None:
        check_resolution(self.resolution, self.tile_size)
        if self.vae.tile_size != self.tile_size:
            raise ConfigError(f"vae.tile_size {self.vae.tile_size} differs from tile_size {self.tile_size}")
        if self.slt.token_dim != self.vae.token_dim:
            raise ConfigError(f"slt.token_dim {self.slt.token_dim} differs from the P-VAE's {self.vae.token_dim}")
        if self.slt.tiles_per_axis != self.tiles_per_axis:
            raise ConfigError(f"slt.tiles_per_axis {self.slt.tiles_per_axis} differs from N/p = {self.tiles_per_axis}")

    @property
    def tiles_per_axis(self) -> int:
        return self.resolution // self.tile_size

    @property
    def n_tokens(self) -> int:
        return self.tiles_per_axis**3

    @property
    def tile_side(self) -> float:
        """Side length of a grid tile in cube units (2p / N): the divisor that normalizes a tile's SDF."""
        return 2.0 * self.tile_size / self.resolution

    @classmethod
    def preset(cls, name: str) -> "ModelConfig":
        """The named preset, ``"tiny"`` or ``"paper"``."""
        try:
            return PRESETS[name]
        except (KeyError, TypeError):
            raise ConfigError(f"unknown model preset {name!r}; choose one of {', '.join(PRESETS)}") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form for checkpoints (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; raises ConfigError on missing or unknown fields."""
        try:
            vae = PVAEConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["vae"].items()})
            slt = SLTConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["slt"].items()})
            return cls(name=data["name"], resolution=data["resolution"], tile_size=data["tile_size"], vae=vae, slt=slt)
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"model configuration is incomplete or has unknown fields ({exc}); "
                              "was it written by another version of poclab?") from None


def _paper() -> ModelConfig:
    vae = PVAEConfig(
        tile_size=32,
        encoder_channels=(32, 64, 128, 256, 512),
        latent_channels=512,
        decoder_channels=(512, 256, 256, 128),
    )
    slt = SLTConfig(token_dim=vae.token_dim)
    return ModelConfig(name="paper", resolution=128, tile_size=32, vae=vae, slt=slt)


def _tiny() -> ModelConfig:
    # Sizes measured on 2 CPU cores (torch 2.13): a batch-64 P-VAE training step of about 0.3 s (the SLT's forward
    # time is below). The latent keeps the paper's 8x compression (4096 samples -> 64 x 2^3 = 512 numbers);
    # 8 channels at 16^3 fall onto a slow convolution path, so the first stage keeps 16.
    vae = PVAEConfig(
        tile_size=16,
        encoder_channels=(16, 32, 64, 128),
        latent_channels=64,
        decoder_channels=(64, 32, 16),
        blocks_per_stage=2,  # the paper's 4 doubles the encoder's cost; 2 keeps encode + decode of a shape < 150 ms
        clamp=4.0 / 16,  # four voxels either side of the surface
        batch_size=64,
    )
    # A CPU schedule: 8000 steps of batch 64 take about three hours on 2 cores (1.5 steps/s were measured at
    # batch 32); the shipped SLT trained longer, in stages (model card). The paper's 1e-5 over 120k steps is for
    # GPUs.
    slt = SLTConfig(
        token_dim=vae.token_dim,
        width=256,
        heads=8,
        ff_dim=512,
        # 6 layers (3.8M parameters, 7.7 MB at float16): a 4-layer SLT's masked L1 was the same on training and
        # validation shapes (0.146 vs 0.151), so it lacked capacity rather than data; 6 keep the forward < 5 ms
        layers=6,
        dropout=0.1,
        lr=3e-4,
        warmup_steps=200,
        steps=8000,
        batch_size=64,
    )
    return ModelConfig(name="tiny", resolution=64, tile_size=16, vae=vae, slt=slt)


PRESETS: dict[str, ModelConfig] = {"tiny": _tiny(), "paper": _paper()}
