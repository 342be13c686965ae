"""A static figure of the surface rescue on one completion: why tiles vanish, and which ones the rule commits.

It draws a :class:`~poclab.experiments.rescue_diagnosis.RescueDiagnosis`, one point per unknown tile:

- left, how deep each tile goes in the ground truth (x) and in the SLT's decoding (y), smallest SDF sample in
  voxels: tiles left of x = 0 reach inside the shape; those above y = 0 decoded to nothing. The vanished tiles (the
  upper left quadrant) sit just above y = 0: the regression's in-between latent decodes to "almost a wall".
- right, the rule's two distances for the tiles that decoded to nothing: a tile below the line d_surface = ratio *
  d_empty is committed to its nearest training tile with surface.

Built without pyplot (nothing global is left open), like :mod:`poclab.widgets.plots.static`.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

KINDS = (  # (name, colour, which tiles) in drawing order
    ("empty in both", "#bab0ac", lambda d: ~d.truth_surface & ~d.predicted_surface),
    ("surface in both", "#4e79a7", lambda d: d.truth_surface & d.predicted_surface),
    ("spurious (only the SLT's)", "#e15759", lambda d: d.spurious),
    ("vanished (only the truth's)", "#f28e2b", lambda d: d.vanished),
)
RESCUED_COLOR = "#59a14f"


def plot_rescue(diagnosis, title: str = "") -> Figure:
    """Two panels, one point per unknown tile of ``diagnosis`` (see the module docstring); rescued tiles ringed."""
    d = diagnosis
    fig = Figure(figsize=(10.5, 4.2), layout="constrained")
    depth, rule = fig.subplots(1, 2)
    for name, color, which in KINDS:
        chosen = which(d)
        depth.scatter(d.truth_min[chosen], d.predicted_min[chosen], s=22, color=color,
                      label=f"{name}: {int(chosen.sum())}")
    _ring(depth, d.truth_min[d.rescued], d.predicted_min[d.rescued], f"rescued: {int(d.rescued.sum())}")
    for line in (depth.axhline, depth.axvline):
        line(0.0, color="black", lw=0.7)
    depth.set(xlabel="ground truth: smallest SDF in the tile (voxels)",
              ylabel="SLT's decoding: smallest SDF (voxels)", title="how deep each unknown tile goes")
    depth.legend(fontsize=7, loc="upper left")

    empty = ~d.predicted_surface
    for name, color, which in KINDS:
        chosen = which(d) & empty
        if chosen.any():
            rule.scatter(d.d_empty[chosen], d.d_surface[chosen], s=22, color=color, label=name)
    _ring(rule, d.d_empty[d.rescued], d.d_surface[d.rescued], "rescued")
    if empty.any():
        top = float(max(d.d_empty[empty].max(), d.d_surface[empty].max() / d.ratio)) * 1.05
        rule.plot([0.0, top], [0.0, d.ratio * top], color="black", lw=0.8,
                  label=f"d_surface = {d.ratio:g} x d_empty")
        rule.legend(fontsize=7, loc="upper left")
    rule.set(xlabel="distance to the nearest training tile without surface",
             ylabel="distance to the nearest with surface",
             title=f"the rule, on the {int(empty.sum())} tiles that decoded to nothing")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def _ring(ax, x: np.ndarray, y: np.ndarray, label: str) -> None:
    if len(x):
        ax.scatter(x, y, s=90, facecolors="none", edgecolors=RESCUED_COLOR, linewidths=1.6, label=label)
