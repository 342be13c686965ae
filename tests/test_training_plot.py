"""The live loss plot: fed by the training hook with exactly the rows of log.csv, redrawn in place, static twin."""

from __future__ import annotations

import numpy as np
import pytest

from poclab.errors import PoclabError
from poclab.train.engine import LossLog
from poclab.train.train_slt import SLTTrainConfig, train_slt
from poclab.train.train_vae import VAETrainConfig, train_vae
from poclab.widgets.plots.training_plot import LossPlot, plot_losses
from conftest import small_config


@pytest.fixture
def records(sphere_and_box_records):
    return sphere_and_box_records


def test_training_hooks_pass_every_logged_row_to_the_plot(records, tmp_path):
    config = small_config()
    vae_plot = LossPlot(("loss", "l1"), redraw_every=2)
    vae = VAETrainConfig(steps=6, batch=4, lr=3e-3, warmup=1, surface_tiles=4, log_every=2, checkpoint_every=100)
    train_vae(config, records, tmp_path / "vae", vae, progress=False, on_log=vae_plot)
    logged = LossLog.read(tmp_path / "vae" / "log.csv")
    assert [r["step"] for r in vae_plot.rows] == [1, 3, 5]
    assert len(logged) == 3
    for row, saved in zip(vae_plot.rows, logged):
        assert row.keys() == saved.keys()
        np.testing.assert_allclose([row[k] for k in row], [saved[k] for k in row], rtol=1e-6)

    slt_rows = []
    slt = SLTTrainConfig(steps=4, batch=2, log_every=1, checkpoint_every=100)
    train_slt(config, records, tmp_path / "vae" / "pvae.pt", tmp_path / "slt", slt, progress=False,
              on_log=slt_rows.append)
    assert [r["step"] for r in slt_rows] == [0, 1, 2, 3]
    assert {"loss", "l1_masked", "l1_known", "lr"} <= set(slt_rows[0])


def test_plot_redraws_one_image_in_place_every_n_rows():
    plot = LossPlot(("loss",), redraw_every=2)
    image, first = plot.image, bytes(plot.image.value)
    assert first.startswith(b"\x89PNG") and repr(plot) == "LossPlot(loss: no steps yet)"
    plot.update({"step": 0, "loss": 1.0})
    assert bytes(plot.image.value) == first  # not yet: one row of two
    plot({"step": 1, "loss": 0.5})
    assert plot.image is image and plot.widget is image and bytes(plot.image.value) != first
    assert repr(plot) == "LossPlot(loss: 2 rows up to step 1)"


def test_static_plot_draws_the_logged_values():
    rows = [{"step": s, "loss": 1.0 / (s + 1), "l1": 0.5 / (s + 1), "lr": 1e-3} for s in range(5)]
    ax = plot_losses(rows, ("loss", "l1")).axes[0]
    assert [line.get_label() for line in ax.lines] == ["loss", "l1"]
    np.testing.assert_allclose(ax.lines[1].get_xdata(), range(5))
    np.testing.assert_allclose(ax.lines[1].get_ydata(), [r["l1"] for r in rows])
    assert ax.get_yscale() == "log"


def test_log_scale_leaves_out_values_it_cannot_draw():
    rows = [{"step": 0, "loss": 0.0}, {"step": 1, "loss": float("nan")}, {"step": 2, "loss": 0.25}]
    line = plot_losses(rows).axes[0].lines[0]
    np.testing.assert_allclose(line.get_xdata(), [2])
    linear = plot_losses(rows, log_scale=False).axes[0]
    np.testing.assert_allclose(linear.lines[0].get_ydata(), [0.0, 0.25])
    assert linear.get_yscale() == "linear"


def test_unknown_loss_name_and_bad_redraw_interval_are_one_line_errors():
    with pytest.raises(PoclabError, match="lacks kl; pick keys from loss, step"):
        plot_losses([{"step": 0, "loss": 1.0}], ("loss", "kl"))
    with pytest.raises(PoclabError, match="redraw_every must be a positive"):
        LossPlot(redraw_every=0)
