"""A live loss plot for training runs, and its static twin.

:class:`LossPlot` is a callback for the ``on_log`` hook of :func:`poclab.train.train_vae.train_vae` and
:func:`poclab.train.train_slt.train_slt`: every logged row (``step``, ``lr`` and the loss terms, exactly what goes
into the run's ``log.csv``) is appended and the curves are redrawn by matplotlib into the PNG bytes of one
``ipywidgets.Image``. The plot updates in place while the training cell runs; it never makes a new figure per step.
:func:`plot_losses` draws the same curves as a static figure, from the rows of a live plot or of a saved log
(:meth:`poclab.train.engine.LossLog.read`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import ipywidgets
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from poclab.errors import PoclabError
from poclab.widgets.viewers.base import Viewer
from poclab.widgets.viewers.slice_viewer import figure_png


def plot_losses(
    rows: Sequence[Mapping[str, float]],
    keys: Sequence[str] = ("loss",),
    *,
    title: str | None = None,
    log_scale: bool = True,
    ax: Axes | None = None,
) -> Figure:
    """Loss curves: one line per name in ``keys`` against the optimizer step (``row["step"]``, 0-based).

    Args:
        rows: logged rows, each with ``step`` and every name in ``keys`` (floats, as in a run's ``log.csv``).
        keys: the loss terms to draw, e.g. ``("loss", "l1")`` for the P-VAE or ``("l1_masked", "l1_known")`` for
            the SLT; terms of very different sizes (the P-VAE's unweighted KL) belong in separate plots.
        log_scale: a logarithmic loss axis (losses fall by orders of magnitude); non-positive values are left out.
        ax: draw into this axes instead of a new figure.

    Returns the figure drawn into. With no rows the axes are empty and say so.
    """
    if ax is None:
        ax = Figure(figsize=(5.6, 3.2), layout="constrained").add_subplot()
    for row in rows:
        absent = [k for k in ("step", *keys) if k not in row]
        if absent:
            raise PoclabError(f"a logged row lacks {', '.join(absent)}; pick keys from {', '.join(sorted(row))}")
    for key in keys:
        points = [(row["step"], row[key]) for row in rows if math.isfinite(row[key]) and (row[key] > 0 or not log_scale)]
        if points:
            steps, values = zip(*points)
            ax.plot(steps, values, label=key, linewidth=1.5)
    if log_scale and ax.lines:
        ax.set_yscale("log")
    if not rows:
        ax.text(0.5, 0.5, "no steps logged yet", ha="center", va="center", transform=ax.transAxes, color="grey")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(True, alpha=0.3)
    if ax.lines:
        ax.legend(loc="upper right")
    if title:
        ax.set_title(title)
    return ax.figure


class LossPlot(Viewer):
    """A loss plot that redraws in place as rows arrive; call it (or :meth:`update`) with each logged row.

    Args:
        keys: the loss terms to draw (see :func:`plot_losses`).
        title: the plot's title.
        redraw_every: redraw after every this many rows (each redraw renders a whole matplotlib figure to PNG, so
            redrawing less often keeps the plot from slowing the training it shows).
        log_scale: a logarithmic loss axis.

    ``rows`` holds every row received; ``image`` is the ipywidgets.Image whose value is replaced.
    """

    def __init__(
        self,
        keys: Sequence[str] = ("loss",),
        *,
        title: str | None = None,
        redraw_every: int = 1,
        log_scale: bool = True,
        dpi: int = 80,
    ):
        if redraw_every < 1:
            raise PoclabError(f"redraw_every must be a positive number of rows, got {redraw_every}")
        self.keys = tuple(keys)
        self.title = title
        self.redraw_every = int(redraw_every)
        self.log_scale = log_scale
        self.dpi = dpi
        self.rows: list[dict[str, float]] = []
        self.image = ipywidgets.Image(format="png")
        self.widget = self.image
        self.redraw()

    def update(self, row: Mapping[str, float]) -> None:
        """Append one logged row; redraw when ``redraw_every`` rows have arrived since the last redraw."""
        self.rows.append({k: float(v) for k, v in row.items()})
        if len(self.rows) % self.redraw_every == 0:
            self.redraw()

    __call__ = update  # so that the plot itself is the ``on_log`` callback

    def redraw(self) -> None:
        """Draw every row received so far into the image."""
        self.image.value = figure_png(self.figure(), self.dpi)

    def figure(self) -> Figure:
        """The curves so far as a static matplotlib figure (the fallback where widgets do not render)."""
        return plot_losses(self.rows, self.keys, title=self.title, log_scale=self.log_scale)

    def __repr__(self) -> str:
        if not self.rows:
            return f"LossPlot({', '.join(self.keys)}: no steps yet)"
        return f"LossPlot({', '.join(self.keys)}: {len(self.rows)} rows up to step {int(self.rows[-1]['step'])})"
