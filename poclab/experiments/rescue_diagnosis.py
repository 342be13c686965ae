"""What the surface rescue reads on one completion, tile by tile: for plots and for teaching the rule.

:class:`~poclab.experiments.surface_rescue.SurfaceRescue` acts on the unknown tiles whose decoded SDF has no zero
crossing. :func:`diagnose_rescue` runs the same steps as :meth:`Completer.complete <poclab.complete.completer.
Completer.complete>` with a rescue (encode the given tiles, one SLT pass, decode the unknown tiles, the rule), and
keeps what each step saw, beside the ground truth's tiles:

- how deep the ground truth and the SLT's decoding go in each unknown tile (its smallest SDF sample, in voxels): a
  tile that the regression left out ("vanished") typically decodes to a minimum just above zero;
- the two latent distances the rule compares, and its verdict.

Conventions: tiles in token order; SDF values in voxels of the model's grid (cube units divided by 2/N), negative
inside; latent distances are L2 in the P-VAE's token space, the rule's own units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from poclab.geometry.tile_sampling import denormalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles
from poclab.models.masks import surface_tiles
from poclab.complete.completer import Completer
from poclab.complete.shape_input import check_grid
from poclab.experiments.surface_rescue import SurfaceRescue


@dataclass(frozen=True)
class RescueDiagnosis:
    """One completion as the rescue sees it, per unknown tile (M of them, token order).

    Attributes:
        tiles: (M,) int, the unknown tiles' token indices.
        truth_min, predicted_min: (M,) float, the smallest SDF sample of the ground truth's tile and of the SLT's
            decoded tile, in voxels (negative: the tile reaches inside the shape).
        truth_surface, predicted_surface: (M,) bool, the tile holds surface (samples of both signs) in the ground
            truth, in the SLT's decoding.
        d_surface, d_empty: (M,) float, L2 distance of the SLT's latent to the nearest exemplar with surface and
            without.
        rescued: (M,) bool, the tiles the rule commits to their nearest surface exemplar (``d_surface < ratio *
            d_empty`` among the tiles without predicted surface).
        ratio: the rule's ratio.
    """

    tiles: np.ndarray
    truth_min: np.ndarray
    predicted_min: np.ndarray
    truth_surface: np.ndarray
    predicted_surface: np.ndarray
    d_surface: np.ndarray
    d_empty: np.ndarray
    rescued: np.ndarray
    ratio: float

    @property
    def vanished(self) -> np.ndarray:
        """(M,) bool: surface in the ground truth, none in the SLT's decoding (the part was left out)."""
        return self.truth_surface & ~self.predicted_surface

    @property
    def spurious(self) -> np.ndarray:
        """(M,) bool: surface in the SLT's decoding, none in the ground truth."""
        return ~self.truth_surface & self.predicted_surface

    def summary(self) -> str:
        """One line: how many unknown tiles vanished, and how many of them and of the others the rule rescues."""
        vanished, rescued = self.vanished, self.rescued
        return (f"{len(self.tiles)} unknown tiles: {int(self.truth_surface.sum())} hold surface in the ground truth, "
                f"{int(vanished.sum())} of them left empty by the SLT; the rescue (ratio {self.ratio:g}) commits "
                f"{int(rescued.sum())} tile(s): {int((rescued & vanished).sum())} of the vanished ones, "
                f"{int((rescued & ~self.truth_surface).sum())} without surface in the ground truth")


def diagnose_rescue(completer: Completer, rescue: SurfaceRescue, sdf: np.ndarray, mask: np.ndarray) -> RescueDiagnosis:
    """The rescue's view of completing ``sdf`` (N, N, N, cube units, the whole shape: it is also the ground truth)
    from the tiles that ``mask`` ((T^3,) bool, True = unknown) leaves given.

    Its ``rescued`` tiles are those of ``RescueCompleter(completer, rescue).complete(sdf, mask).rescued``.
    """
    resolution, p = completer.config.resolution, completer.config.tile_size
    sdf = check_grid(sdf, resolution)
    mask = completer.check_mask(mask)
    voxel = 2.0 / resolution
    if not mask.any():  # nothing unknown: nothing for the rescue to look at
        none = np.zeros(0)
        return RescueDiagnosis(np.zeros(0, np.int64), none, none, none.astype(bool), none.astype(bool), none, none,
                               none.astype(bool), rescue.ratio)
    tokens = completer.encode_grid(sdf, which=~mask)  # [T^3, D], zeros at unknown tiles
    unknown = completer.predict_tokens(tokens, mask)[torch.from_numpy(mask)]  # [M, D]
    decoded = denormalize_grid_tiles(completer.pvae.decode_tokens(unknown).numpy(), resolution)  # [M, p, p, p]
    truth = grid_to_tiles(sdf, p)[mask]  # [M, p, p, p]
    predicted_surface = surface_tiles(decoded)
    rule = rescue.rescue(unknown, torch.from_numpy(predicted_surface))  # its verdict and the distances it compared
    return RescueDiagnosis(
        tiles=np.flatnonzero(mask), truth_min=truth.reshape(len(truth), -1).min(axis=1) / voxel,
        predicted_min=decoded.reshape(len(decoded), -1).min(axis=1) / voxel,
        truth_surface=surface_tiles(truth), predicted_surface=predicted_surface,
        d_surface=rule.d_surface.numpy(), d_empty=rule.d_empty.numpy(), rescued=rule.rescued.numpy(),
        ratio=rescue.ratio,
    )
