"""Inputs that are fine and weights that are not: the errors blame the right one (a checkpoint, a setting, a grid)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from completion_helpers import small_completer, sphere_grid
from poclab.errors import CheckpointError, ConfigError, SDFError
from poclab.models.masks import task_mask
from poclab.complete.refine import refine_codes


def _poison(module: torch.nn.Module) -> None:
    """Every floating-point parameter of ``module`` becomes NaN (a damaged file, or a run that diverged)."""
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.fill_(float("nan"))


def test_nan_weights_are_blamed_on_the_checkpoint_not_the_shape():
    sdf, mask = sphere_grid(32, 0.5), task_mask("Half", 4)
    completer = small_completer()
    assert np.isfinite(completer.complete(sdf, mask).sdf).all()  # the same shape with sound weights
    _poison(completer.slt)
    with pytest.raises(CheckpointError, match="the models produced NaN or infinite values"):
        completer.complete(sdf, mask)
    with pytest.raises(CheckpointError, match="damaged or its training diverged"):
        completer.complete_grid(sdf, mask)  # the path `poclab evaluate` takes


def test_grids_that_are_not_signed_distances_are_refused():
    completer = small_completer()
    sdf, mask = sphere_grid(32, 0.5), task_mask("Half", 4)
    with pytest.raises(SDFError, match="holds bool values, not floating-point signed distances"):
        completer.complete(sdf < 0, mask)  # an occupancy grid: True inside
    with pytest.raises(SDFError, match="holds int64 values"):
        completer.complete((sdf * 100).astype(np.int64), mask)
    too_big = sdf.astype(np.float64)
    too_big[0, 0, 0] = 1e300  # finite in float64, infinite once float32
    with pytest.raises(SDFError, match="NaN or infinite"):
        completer.complete(too_big, mask)


def test_refinement_says_which_setting_or_file_is_at_fault():
    completer = small_completer()
    sdf = sphere_grid(32, 0.5)
    for bad, says in (({"lr": 1e300}, "learning rate must be in"), ({"lr": float("nan")}, "learning rate must be in"),
                      ({"noise": 1e300}, "noise must be a standard deviation in"),
                      ({"noise": float("inf")}, "noise must be a standard deviation in")):
        with pytest.raises(ConfigError, match=says):
            refine_codes(completer.pvae, sdf, steps=2, resolution=32, **bad)
    at_the_bounds = refine_codes(completer.pvae, sdf, steps=3, lr=10.0, noise=1e3, resolution=32)
    assert np.isfinite(at_the_bounds.history.tile_errors).all()  # the largest settings allowed still compute
    _poison(completer.pvae)
    with pytest.raises(CheckpointError, match="the P-VAE decodes its own codes of this shape to NaN"):
        refine_codes(completer.pvae, sdf, steps=2, resolution=32)


def test_checkpoint_paths_are_paths():
    from poclab.complete.completer import Completer

    for bad in ("", 123):
        with pytest.raises(CheckpointError, match="must be a file path"):
            Completer.from_checkpoints(bad)
        with pytest.raises(CheckpointError, match="the slt checkpoint must be a file path"):
            Completer.from_checkpoints(None, bad)
