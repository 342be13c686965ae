"""SLT-AD and the chained completions of the paper's refined-latent experiment (paper appendix A.1, Table 5).

SLT-AD is an SLT trained with ``poclab train slt --targets refined``: its inputs are the P-VAE encoder means of the
*given* tiles of a partial shape (unknown tiles get its mask token), exactly what the SLT sees; its targets are the
AutoDecoder-refined codes (:mod:`poclab.complete.refine`) of the *complete* shape, for every tile. The paper's
question is whether such a model also learns to do the expensive refinement for free.

The four variants of the paper's Table 5, for one shape and a task mask (True = unknown):

- ``SLT``: the plain completion (:meth:`Completer.complete`).
- ``SLT-AD``: the same with SLT-AD in place of the SLT.
- ``SLT + SLT-AD``: the SLT completes; its output is decoded into an SDF, *every* tile of that SDF is encoded again
  (encoder means, the inputs SLT-AD was trained on) and SLT-AD runs with nothing masked, as a refinement
  ("on the resulting SDF, the SLT-AD without masking").
- ``SLT-AD + SLT-AD``: SLT-AD completes the partial input, then refines its own decoded output unmasked as above.

Our reading of two points the paper leaves open: the second pass re-encodes the decoded SDF rather than feeding the
first pass's tokens straight in (the text says it runs "on the resulting SDF"), and the refining pass's decoded grid
is the result for every tile, given ones included. The one-pass variants keep the given tiles as ``keep_given``
says (by default the input's own SDF), like :class:`~poclab.complete.completer.Completer`.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from poclab.errors import CheckpointError, MaskError
from poclab.models.checkpoint import WEIGHTS_DIR
from poclab.models.slt import SLT as SLTModel
from poclab.complete.completer import (
    UNCONDITIONAL_WARNING,
    CompletionResult,
    Completer,
    checkpoint_path,
    load_slt_over,
)
from poclab.complete.shape_input import check_grid, surface_mesh

# The tiny SLT-AD shipped beside the tiny P-VAE and SLT (poclab/weights/MODEL_CARD.md).
SHIPPED_SLT_AD = WEIGHTS_DIR / "tiny_slt_ad.pt"

SLT, SLT_AD, SLT_PLUS_AD, AD_PLUS_AD = "SLT", "SLT-AD", "SLT + SLT-AD", "SLT-AD + SLT-AD"
VARIANTS = (SLT, SLT_AD, SLT_PLUS_AD, AD_PLUS_AD)
# (model of the completion pass, whether SLT-AD refines the result unmasked)
_STAGES = {SLT: ("slt", False), SLT_AD: ("slt_ad", False), SLT_PLUS_AD: ("slt", True), AD_PLUS_AD: ("slt_ad", True)}

# Paper, appendix A.1, Table 5 (ShapeNet, 128^3); IN as a fraction, like the completion table. The SLT rows are the
# completion table's Half and Oct rows.
PAPER_SLT_AD: dict[str, dict[str, dict[str, float]]] = {
    SLT: {
        "half": dict(iou=0.7466, f1=0.8468, cd=1.0221, hd=0.0765, nc=0.9200, **{"in": 0.4196}, cmp=0.9067),
        "oct": dict(iou=0.5884, f1=0.7336, cd=1.2467, hd=0.0966, nc=0.8589, **{"in": 0.6034}, cmp=0.8404),
    },
    SLT_AD: {
        "half": dict(iou=0.7237, f1=0.8344, cd=1.2065, hd=0.0846, nc=0.9119, **{"in": 0.4767}, cmp=0.9086),
        "oct": dict(iou=0.6127, f1=0.7121, cd=1.8994, hd=0.1010, nc=0.8694, **{"in": 0.5704}, cmp=0.8279),
    },
    SLT_PLUS_AD: {
        "half": dict(iou=0.6867, f1=0.8101, cd=1.0039, hd=0.0811, nc=0.8976, **{"in": 0.5268}, cmp=0.8696),
        "oct": dict(iou=0.5878, f1=0.6848, cd=1.6883, hd=0.0970, nc=0.8557, **{"in": 0.6052}, cmp=0.7729),
    },
    AD_PLUS_AD: {
        "half": dict(iou=0.6780, f1=0.7969, cd=0.9111, hd=0.0880, nc=0.8923, **{"in": 0.5528}, cmp=0.8658),
        "oct": dict(iou=0.5912, f1=0.6795, cd=1.4225, hd=0.0940, nc=0.8560, **{"in": 0.6167}, cmp=0.7767),
    },
}


class VariantCompleter:
    """The SLT and SLT-AD over one P-VAE, completing a shape with any of :data:`VARIANTS`.

    Args:
        completer: the P-VAE and the plain SLT.
        slt_ad: an SLT over the same tokens (its depth and width may differ) trained on refined targets.
    """

    def __init__(self, completer: Completer, slt_ad: SLTModel) -> None:
        # SLT-AD only has to speak the P-VAE's tokens; its depth and width may differ from the SLT's
        config, theirs = completer.config, slt_ad.config
        if (theirs.token_dim, theirs.tiles_per_axis) != (config.vae.token_dim, config.tiles_per_axis):
            raise CheckpointError(
                f"SLT-AD reads {theirs.tiles_per_axis}^3 tokens of {theirs.token_dim} numbers but the P-VAE makes "
                f"{config.tiles_per_axis}^3 of {config.vae.token_dim}; train SLT-AD on latents of the same P-VAE"
            )
        self.slt = completer
        self.slt_ad = Completer(completer.pvae, slt_ad, replace(config, slt=theirs), completer.pvae_path,
                                completer.keep_given, completer.runtime)

    @classmethod
    def from_checkpoints(
        cls,
        pvae_path: str | Path | None,
        slt_path: str | Path | None,
        slt_ad_path: str | Path | None = None,
        keep_given: str = "sdf",
        runtime: str = "torch",
    ) -> "VariantCompleter":
        """Load the P-VAE, the SLT and SLT-AD (shipped tiny weights when a path is None); ``keep_given`` and
        ``runtime`` as in :class:`~poclab.complete.completer.Completer`.

        Raises:
            CheckpointError: as :meth:`Completer.from_checkpoints` for either SLT, or SLT-AD's checkpoint was not
                trained on refined targets.
        """
        base = Completer.from_checkpoints(pvae_path, slt_path, keep_given=keep_given, runtime=runtime)
        # Loaded and checked first, so that a file of the wrong kind (a P-VAE, say) is named as such, not as an SLT
        # that was trained on the wrong targets.
        slt_ad = load_slt_over(base.config, base.pvae_path, checkpoint_path(slt_ad_path, "SLT-AD", SHIPPED_SLT_AD))
        targets = slt_ad.extra.get("targets")
        if targets != "refined":
            raise CheckpointError(
                f"{slt_ad.path} was not trained on refined codes (targets {targets or 'means'!r}); "
                "train SLT-AD with `poclab train slt --targets refined`"
            )
        return cls(base, slt_ad.model)

    def complete(self, sdf: np.ndarray, mask: np.ndarray, variant: str) -> CompletionResult:
        """Complete ``sdf`` from its given tiles (``mask`` True = unknown) with one of :data:`VARIANTS`.

        Timings (ms) sum over both passes; ``mask`` and ``given`` are the task's, whatever the second pass sees.

        Raises:
            MaskError: an unknown variant or a mask of the wrong size. ResolutionError: a grid of the wrong size.
        """
        if variant not in _STAGES:
            raise MaskError(f"unknown completion variant {variant!r}; choose one of {', '.join(VARIANTS)}")
        first, refine = _STAGES[variant]
        start = time.perf_counter()
        sdf = check_grid(sdf, self.slt.config.resolution)
        mask = self.slt.check_mask(mask)
        timings = dict(encode=0.0, slt=0.0, decode=0.0)
        grid = getattr(self, first).complete_grid(sdf, mask, timings)
        if refine:
            grid = self.slt_ad.complete_grid(grid, np.zeros_like(mask), timings, keep_given="predicted")
        t0 = time.perf_counter()
        mesh = surface_mesh(grid)
        timings["marching_cubes"] = _ms(time.perf_counter() - t0)
        timings["total"] = _ms(time.perf_counter() - start)
        notes = [] if (~mask).any() else [UNCONDITIONAL_WARNING]
        if len(mesh.faces) == 0:
            notes.append("the completed SDF has no zero crossing: the mesh is empty")
        given = tuple(int(i) for i in np.flatnonzero(~mask))
        return CompletionResult(grid, mesh, mask, given, timings, tuple(notes))


def _ms(seconds: float) -> float:
    return round(1000.0 * seconds, 3)
