"""Frozen configurations of the P-VAE and the SDF-Latent-Transformer, with the named presets ``tiny`` and ``paper``.

``paper`` is the architecture of the paper (N = 128, p = 32 and tokens of 512 x 2^3 = 4096 numbers: paper section 3
and appendix D, Table 13) with an SLT of 20 layers of width 2048, a size the paper does not state and the authors'
code uses (``docs/differences.md``). ``tiny`` keeps every code path (same stages, same token layout, same
4 x 4 x 4 = 64 tokens) at N = 64, p = 16 with channel counts small enough that both models train on two CPU cores.

These configurations hold architecture only: what shapes the weights and the function they compute. Training
settings (learning rates, batches, steps, the KL weight, the masking ratio) are the trainers' own frozen dataclasses,
:class:`poclab.train.train_vae.VAETrainConfig` and :class:`poclab.train.train_slt.SLTTrainConfig`.

Units. The P-VAE sees tile SDFs divided by the tile's side length (``docs/conventions.md``): a grid tile has side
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
# Fields that configs saved by earlier versions carried beside the architecture; from_dict skips them.
LEGACY_TRAINING_FIELDS = {
    "vae": frozenset({"kl_weight", "lr", "batch_size"}),
    "slt": frozenset({"random_mask_ratio", "lr", "betas", "weight_decay", "warmup_steps", "steps", "batch_size",
                      "retrieval_hint"}),
}


@dataclass(frozen=True)
class PVAEConfig:
    """The tile autoencoder, P-VAE (paper section 3.1, Figure 2 left; architecture in appendix D).

    The encoder has one residual stage per resolution p, p/2, ..., 2 (so ``log2(p)`` stages, with
    ``encoder_channels[s]`` channels at stage s); the decoder has one DecoderLayer per doubling 2 -> 4 -> ... -> p
    (``log2(p) - 1`` layers, ``decoder_channels[l]`` output channels each), then a 1x1 conv to one channel.

    The last four fields choose between poclab's network (the defaults) and the one of the authors' public code
    (:data:`AUTHORS_PVAE`, used to run their released weights; ``docs/import_weights.md``):

    - ``pool_kernel``: the downsampling max-pool's kernel (stride 2; padding 1 for kernel 3);
    - ``transposed_input``: what a decoder layer's transposed convolution reads: the layer's input (``"input"``,
      in -> out channels) or the output of its conv and BatchNorm (``"conv"``, out -> out channels), as the
      trilinear branch does;
    - ``last_decoder_norm``: whether the last decoder layer has a BatchNorm (without one its conv has a bias);
    - ``latent_layout``: the order of a latent's entries. ``"channels"``: the encoder's [C, 2, 2, 2] output as it
      is, so a token lists each channel's 8 positions in turn. ``"positions"``: the authors' order, in which that
      output is reinterpreted position by position (the C channels of position 0, then of position 1, ...),
      which scrambles it before the decoder sees it.
    """

    tile_size: int
    encoder_channels: tuple[int, ...]
    latent_channels: int
    decoder_channels: tuple[int, ...]
    blocks_per_stage: int = 4
    logvar_range: tuple[float, float] = (-30.0, 20.0)
    clamp: float | None = None  # in tile-normalized units; one voxel is 1 / tile_size
    pool_kernel: int = 2
    transposed_input: str = "input"
    last_decoder_norm: bool = True
    latent_layout: str = "channels"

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
        if self.pool_kernel not in (2, 3):
            raise ConfigError(f"pool_kernel must be 2 or 3, got {self.pool_kernel!r}")
        if self.transposed_input not in ("input", "conv"):
            raise ConfigError(f"transposed_input must be 'input' or 'conv', got {self.transposed_input!r}")
        if self.latent_layout not in ("channels", "positions"):
            raise ConfigError(f"latent_layout must be 'channels' or 'positions', got {self.latent_layout!r}")

    @property
    def token_dim(self) -> int:
        """Numbers per token: latent_channels * 2 * 2 * 2."""
        return self.latent_channels * LATENT_SIZE**3


# The P-VAE of the authors' public code, as PVAEConfig settings (``dataclasses.replace(vae, **AUTHORS_PVAE)``).
AUTHORS_PVAE = dict(pool_kernel=3, transposed_input="conv", last_decoder_norm=False, latent_layout="positions")


@dataclass(frozen=True)
class SLTConfig:
    """The SDF-Latent-Transformer (paper section 3.2, Figure 2 right).

    ``norm_first=True`` (pre-LayerNorm blocks): the residual stream is normalized only by the final LayerNorm,
    the pairing of GPT-2, ViT and MAE; pre-norm stacks keep gradients well scaled through deep stacks (the
    paper preset's 20 layers) and tolerate short warm-ups.
    """

    token_dim: int
    tiles_per_axis: int = 4
    width: int = 2048
    heads: int = 16
    ff_dim: int = 2048
    layers: int = 20
    dropout: float = 0.1
    norm_first: bool = True

    def __post_init__(self) -> None:
        if self.width % self.heads:
            raise ConfigError(f"width {self.width} must be divisible by heads {self.heads}")

    @property
    def n_tokens(self) -> int:
        return self.tiles_per_axis**3

    def architecture(self) -> dict[str, Any]:
        """The fields that shape the network's weights and function (every field but dropout)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "dropout"}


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
        """Inverse of :meth:`to_dict`; raises ConfigError on missing or unknown fields.

        Training settings that older versions saved in these sections (:data:`LEGACY_TRAINING_FIELDS`) are
        skipped: a run's training settings are recorded beside its config, in the checkpoint's ``extra``.
        """

        def section(name: str) -> dict[str, Any]:
            return {k: tuple(v) if isinstance(v, list) else v for k, v in data[name].items()
                    if k not in LEGACY_TRAINING_FIELDS[name]}

        try:
            vae, slt = PVAEConfig(**section("vae")), SLTConfig(**section("slt"))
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
    # The latent keeps the paper's 8x compression (4096 samples -> 64 x 2^3 = 512 numbers). The first stage keeps
    # 16 channels because 8 channels at 16^3 fall onto a slow convolution path of oneDNN.
    vae = PVAEConfig(
        tile_size=16,
        encoder_channels=(16, 32, 64, 128),
        latent_channels=64,
        decoder_channels=(64, 32, 16),
        blocks_per_stage=2,  # the paper's 4 double the encoder's cost on a CPU
        clamp=4.0 / 16,  # four voxels either side of the surface
    )
    # 6 layers rather than 4: a 4-layer SLT fits its training shapes no better than unseen ones, so it lacks
    # capacity rather than data (the model card).
    slt = SLTConfig(token_dim=vae.token_dim, width=256, heads=8, ff_dim=512, layers=6, dropout=0.1)
    return ModelConfig(name="tiny", resolution=64, tile_size=16, vae=vae, slt=slt)


PRESETS: dict[str, ModelConfig] = {"tiny": _tiny(), "paper": _paper()}
