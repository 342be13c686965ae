"""SLT-AD: training on cached refined codes, the chained variants of Table 5, and their evaluation rows."""

from __future__ import annotations

import json
import types
from dataclasses import replace

import numpy as np
import pytest
import torch

from completion_helpers import Record, save_small_models, small_completer, small_config, sphere_grid, with_surface
from poclab.cli import main
from poclab.errors import CheckpointError, MaskError
from poclab.geometry.metrics import iou
from poclab.models.checkpoint import load_checkpoint, save_checkpoint
from poclab.errors import ConfigError
from poclab.models.config import ModelConfig
from poclab.models.pvae import PVAE
from poclab.models.masks import task_mask
from poclab.models.slt import SLT
from poclab.train.engine import LossLog
from poclab.evaluate.evaluation import PAPER_COMPLETION, EvaluationConfig, evaluate
from poclab.train.latent_cache import build_latent_cache, load_frozen_pvae, refined_shape_latents
from poclab.complete.refine import RefineSettings
from poclab.complete.slt_ad import PAPER_SLT_AD, SHIPPED_SLT_AD, SLT_AD, VARIANTS, VariantCompleter
from poclab.train.train_slt import SLTTrainConfig, train_slt

RESOLUTION = 32


@pytest.fixture(scope="module")
def variants() -> VariantCompleter:
    mask = task_mask("Half", 4)
    completer = with_surface(small_completer(0), sphere_grid(RESOLUTION, 0.55), mask)
    torch.manual_seed(1)
    return VariantCompleter(completer, SLT(completer.config.slt).eval())


def test_each_variant_is_its_passes_run_by_hand(variants):
    sdf, mask = sphere_grid(RESOLUTION, 0.55, (0.0, 0.1, 0.0)), task_mask("Oct", 4)
    slt, ad = variants.slt, variants.slt_ad
    nothing_masked = np.zeros(64, bool)
    expected = {
        "SLT": slt.complete(sdf, mask).sdf,
        "SLT-AD": ad.complete(sdf, mask).sdf,
        # the refining pass decodes the SLT-AD's output everywhere (keeping the given tiles would return its input)
        "SLT + SLT-AD": ad.complete_grid(slt.complete(sdf, mask).sdf, nothing_masked, keep_given="predicted"),
        "SLT-AD + SLT-AD": ad.complete_grid(ad.complete(sdf, mask).sdf, nothing_masked, keep_given="predicted"),
    }
    assert tuple(expected) == VARIANTS
    outputs = {}
    for variant in VARIANTS:
        result = variants.complete(sdf, mask, variant)
        np.testing.assert_array_equal(result.sdf, expected[variant])
        assert np.array_equal(result.mask, mask) and result.given == tuple(np.flatnonzero(~mask))
        assert result.timings["total"] >= result.timings["slt"] > 0
        outputs[variant] = result.sdf
    # four different models/chains, four different grids
    assert len({o.tobytes() for o in outputs.values()}) == 4


def test_variant_errors(variants, tmp_path):
    sdf = sphere_grid(RESOLUTION, 0.5)
    with pytest.raises(MaskError, match="SLT-AD \\+ SLT-AD"):
        variants.complete(sdf, task_mask("Half", 4), "SLT-AD twice")
    with pytest.raises(MaskError, match="64 boolean"):
        variants.complete(sdf, np.zeros(8, bool), SLT_AD)
    pvae, slt = save_small_models(tmp_path)
    with pytest.raises(CheckpointError, match="--targets refined"):
        VariantCompleter.from_checkpoints(pvae, slt, slt)  # a plain SLT is not SLT-AD
    with pytest.raises(CheckpointError, match="holds a pvae checkpoint but a slt one is needed"):
        VariantCompleter.from_checkpoints(pvae, slt, pvae)  # nor is a P-VAE, and the error says which it is
    with pytest.raises(CheckpointError, match="must be a file path"):
        VariantCompleter.from_checkpoints(pvae, slt, "")


def test_shipped_slt_ad_is_the_default():
    shipped = VariantCompleter.from_checkpoints(None, None)
    named = VariantCompleter.from_checkpoints(None, None, SHIPPED_SLT_AD)
    a, b = shipped.slt_ad.slt.state_dict(), named.slt_ad.slt.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert a.keys() != shipped.slt.slt.state_dict().keys()  # SLT-AD (4 layers), not the plain SLT (6)
    assert shipped.slt_ad.pvae is shipped.slt.pvae  # one P-VAE under both transformers


def test_paper_table_10_has_four_variants_on_half_and_oct():
    assert set(PAPER_SLT_AD) == set(VARIANTS)
    assert all(set(rows) == {"half", "oct"} for rows in PAPER_SLT_AD.values())
    assert PAPER_SLT_AD["SLT"] == {t: PAPER_COMPLETION[t] for t in ("half", "oct")}  # the same SLT rows
    assert PAPER_SLT_AD["SLT-AD + SLT-AD"]["half"]["cd"] == 0.9111


def test_evaluate_reports_the_four_variants_beside_the_paper(variants):
    shapes = [types.SimpleNamespace(id=f"s{i}", category=c, sdf=sphere_grid(RESOLUTION, r, (0.0, 0.1 * i, 0.0)))
              for i, (c, r) in enumerate((("ball", 0.5), ("blob", 0.6)))]
    config = EvaluationConfig(tasks=("half", "oct"), points=300, baselines=False, vae_recon=False)
    report = evaluate(variants.slt, shapes, config, progress=False, slt_ad=variants)
    half = [r.method for r in report.rows if r.task == "half"]
    assert half == ["SLT", "SLT-AD", "SLT + SLT-AD", "SLT-AD + SLT-AD",
                    "paper", "paper SLT-AD", "paper SLT + SLT-AD", "paper SLT-AD + SLT-AD"]
    paper_ad = next(r for r in report.rows if r.method == "paper SLT-AD" and r.task == "oct")
    assert paper_ad.metrics["iou"] == 0.6127
    # a per-shape score is the metric of that variant's own completion
    mask = task_mask("Oct", 4, 0)  # the Oct mask does not depend on the seed
    chained = variants.complete(shapes[1].sdf, mask, "SLT + SLT-AD").sdf
    score = next(s for s in report.shapes if s["shape_id"] == "s1" and s["method"] == "SLT + SLT-AD"
                 and s["task"] == "oct")
    assert score["metrics"]["iou"] == pytest.approx(iou(chained, shapes[1].sdf))
    assert "paper SLT-AD + SLT-AD" in report.format_table() and "0.9111" in report.format_table()


def test_slt_ad_trains_on_cached_refined_codes(tmp_path):
    config = small_config()
    pvae, _ = save_small_models(tmp_path)
    records = [Record(f"s{i}", sphere_grid(RESOLUTION, r)) for i, r in enumerate((0.5, 0.65))]
    refine = RefineSettings(steps=3, lr=0.05, seed=2)
    common = dict(steps=3, batch=2, lr=1e-3, warmup=1, log_every=1)
    cache = tmp_path / "cache"
    train_slt(config, records, pvae, tmp_path / "ad", SLTTrainConfig(**common, targets="refined", refine=refine),
              cache_dir=cache, progress=False)
    refined_files = list(cache.glob("refined-*.npy"))
    assert len(refined_files) == 1 and len(list(cache.glob("latents-*.npy"))) == 1
    refined, means = np.load(refined_files[0]), np.load(next(cache.glob("latents-*.npy")))
    assert refined.shape == means.shape == (2, 64, config.vae.token_dim) and not np.array_equal(refined, means)
    # shape 1 of the cache is that shape refined with its own seed
    model = load_frozen_pvae(pvae, config)
    np.testing.assert_array_equal(refined[1], refined_shape_latents(model, records[1].sdf, config, refine, 1))
    # found in the cache the second time, not refined again
    stamp = refined_files[0].stat().st_mtime_ns
    again = build_latent_cache(records, pvae, config, cache, progress=False, refine=refine)
    assert np.array_equal(again, refined) and refined_files[0].stat().st_mtime_ns == stamp

    checkpoint = load_checkpoint(tmp_path / "ad" / "slt.pt", "slt")
    assert checkpoint.extra["targets"] == "refined" and checkpoint.extra["train"]["refine"]["steps"] == 3
    # same seed, same masks and initial weights: only the targets differ, and so does the first loss
    train_slt(config, records, pvae, tmp_path / "plain", SLTTrainConfig(**common), cache_dir=cache, progress=False)
    ad_log, plain_log = LossLog.read(tmp_path / "ad" / "log.csv"), LossLog.read(tmp_path / "plain" / "log.csv")
    assert np.isfinite([row["loss"] for row in ad_log]).all() and ad_log[0]["loss"] != plain_log[0]["loss"]
    assert load_checkpoint(tmp_path / "plain" / "slt.pt", "slt").extra["train"]["targets"] == "means"
    with pytest.raises(ConfigError, match="refined"):
        SLTTrainConfig(targets="optimized")


def test_cli_trains_slt_ad_on_refined_targets(tmp_path, capsys, synthetic_dataset):
    tiny = ModelConfig.preset("tiny")
    torch.manual_seed(0)
    pvae = save_checkpoint(tmp_path / "tiny_pvae.pt", PVAE(tiny.vae), tiny, kind="pvae")
    root = synthetic_dataset(2, tiny.resolution, categories=("vase",), splits=(1.0, 0.0, 0.0))
    out = tmp_path / "slt_ad"
    assert main(["train", "slt", "--data", str(root), "--vae", str(pvae), "--targets", "refined",
                 "--set", "refine_steps=1", "--steps", "1", "--batch", "2", "--out", str(out), "--quiet",
                 "--layers", "2"]) == 0
    assert "trained slt" in capsys.readouterr().out
    trained = load_checkpoint(out / "slt.pt", "slt")
    assert trained.extra["targets"] == "refined" and trained.config.slt.layers == 2
    assert trained.config.slt == replace(tiny.slt, layers=2)
    assert len(list((root / "cache").glob("refined-*.npy"))) == 1

    assert main(["train", "slt", "--vae", str(pvae), "--targets", "refined", "--set", "refine_steps=0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("poclab: error: ") and "positive number of steps" in err[0]
    assert main(["train", "slt", "--vae", str(pvae), "--layers", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--layers must be positive" in err[0]


def test_cli_evaluates_the_four_rows(tmp_path, capsys, synthetic_dataset):
    root = synthetic_dataset(4, RESOLUTION, categories=("vase", "mug"), splits=(0.5, 0.0, 0.5))
    pvae, slt = save_small_models(tmp_path)
    torch.manual_seed(5)
    slt_ad = save_checkpoint(tmp_path / "slt_ad.pt", SLT(small_config().slt), small_config(), kind="slt",
                             extra={"targets": "refined"})
    report_path = tmp_path / "table.json"
    assert main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt),
                 "--slt-ad", str(slt_ad), "--points", "300", "--limit", "1", "--no-baselines",
                 "-o", str(report_path)]) == 0
    table = capsys.readouterr().out
    assert "SLT-AD + SLT-AD" in table and "0.6127" in table
    rows = json.loads(report_path.read_text())["rows"]
    assert {r["task"] for r in rows} == {"recon", "half", "oct"}  # Half and Oct by default, as in the paper
    for task in ("half", "oct"):
        ours = [r["method"] for r in rows if r["task"] == task and not r["method"].startswith("paper")]
        assert ours == list(VARIANTS)

    assert main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt),
                 "--slt-ad", str(slt)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--targets refined" in err[0]


def test_slt_ad_may_differ_in_depth_but_not_in_tokens():
    completer = small_completer(0)
    config = completer.slt.config
    deeper = SLT(replace(config, layers=config.layers + 1)).eval()
    assert VariantCompleter(completer, deeper).slt_ad.slt is deeper
    with pytest.raises(CheckpointError, match="same P-VAE"):
        VariantCompleter(completer, SLT(replace(config, token_dim=config.token_dim * 2)).eval())
