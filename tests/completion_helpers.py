"""Small randomly initialized models and analytic grids shared by the completion, baseline and evaluation tests.

The models use the real code paths (P-VAE stages, SLT, checkpoints) at a size that runs in milliseconds:
N = 32, p = 8, 4 x 4 x 4 tiles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from poclab.geometry.grid import cell_centers
from poclab.geometry.tiles import grid_to_tiles, tiles_to_grid
from poclab.models.checkpoint import save_checkpoint
from poclab.models.config import ModelConfig, PVAEConfig, SLTConfig
from poclab.models.pvae import PVAE
from poclab.models.sampler import FlowSampler
from poclab.models.slt import SLT
from poclab.complete.completer import Completer


def small_config(name: str = "small") -> ModelConfig:
    vae = PVAEConfig(tile_size=8, encoder_channels=(4, 8, 8), latent_channels=4, decoder_channels=(8, 4),
                     blocks_per_stage=1, clamp=0.5)
    slt = SLTConfig(token_dim=vae.token_dim, width=32, heads=2, ff_dim=32, layers=1)
    return ModelConfig(name=name, resolution=32, tile_size=8, vae=vae, slt=slt)


def small_completer(seed: int = 0) -> Completer:
    config = small_config()
    torch.manual_seed(seed)
    return Completer(PVAE(config.vae), SLT(config.slt), config)


def save_small_models(directory: Path, seed: int = 0) -> tuple[Path, Path]:
    """Write the P-VAE and SLT of :func:`small_completer` as checkpoints; -> (pvae path, slt path)."""
    completer = small_completer(seed)
    pvae = save_checkpoint(directory / "pvae.pt", completer.pvae, completer.config, kind="pvae")
    slt = save_checkpoint(directory / "slt.pt", completer.slt, completer.config, kind="slt")
    return pvae, slt


def perturbed(sampler: FlowSampler, seed: int = 0) -> FlowSampler:
    """``sampler`` with random weights in its state and time inputs (which start at zero), so that draws differ."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in (sampler.state_in, sampler.time_mlp[2]):
            layer.weight.copy_(0.05 * torch.randn(layer.weight.shape, generator=generator))
    return sampler.eval()


def small_data_set_and_sampler(directory: Path) -> tuple[Path, Path, Path, Path]:
    """A data set of four shapes at 32^3 (two train, two test) and the checkpoints of :func:`save_small_models`
    with a perturbed sampler over them; -> (data set, pvae path, slt path, sampler path)."""
    from poclab.data.dataset import build_dataset
    from poclab.models.checkpoint import load_checkpoint

    root = build_dataset(directory / "ds", count=4, resolution=32, categories=("vase", "mug"),
                         splits=(0.5, 0.0, 0.5), progress=False)
    pvae, slt = save_small_models(directory)
    small = load_checkpoint(slt, "slt")
    sampler = save_checkpoint(directory / "sampler.pt", perturbed(FlowSampler.from_slt(small.model)), small.config,
                              "sampler")
    return Path(root), pvae, slt, sampler


def sphere_grid(resolution: int, radius: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(N, N, N) float32 exact SDF of a sphere on the cell-centred grid."""
    c = cell_centers(resolution)
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    d = np.sqrt((x - center[0]) ** 2 + (y - center[1]) ** 2 + (z - center[2]) ** 2) - radius
    return d.astype(np.float32)


def with_surface(completer: Completer, sdf: np.ndarray, mask: np.ndarray) -> Completer:
    """Shift the decoder's output bias so that the completion of ``sdf`` under ``mask`` crosses zero.

    Random weights decode to a nearly constant field of one sign; centring it on its median gives marching cubes a
    surface, so the mesh paths run on untrained models too.
    """
    values = completer.complete(sdf, mask).sdf / completer.config.tile_side  # tile-normalized units
    final = completer.pvae.decoder.layers[-1]
    with torch.no_grad():
        final.bias -= float(np.median(values))
    return completer


def keep_given_tiles(completed: np.ndarray, sdf: np.ndarray, mask: np.ndarray, tile_size: int) -> np.ndarray:
    """Reference: ``completed`` (N, N, N) with every given tile (``mask`` (T^3,) False) replaced by ``sdf``'s."""
    tiles = grid_to_tiles(np.asarray(completed, np.float32), tile_size).copy()
    given = ~np.asarray(mask, bool).reshape(-1)
    tiles[given] = grid_to_tiles(np.asarray(sdf, np.float32), tile_size)[given]
    return tiles_to_grid(tiles)


@dataclass(frozen=True)
class Record:
    """A training shape as the latent cache and the trainers read it: an id and its SDF (no mesh needed)."""

    id: str
    sdf: np.ndarray
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
