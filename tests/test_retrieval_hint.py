"""The retrieval hint: leave-one-out retrieval in training against the baseline's search, the SLT's hint input
(zero-initialised: a plain SLT's function), training with it, and completion reading hints from an index."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from completion_helpers import small_completer, sphere_grid, with_surface
from poclab.errors import CheckpointError, ConfigError, DatasetError, MaskError
from poclab.models.checkpoint import load_checkpoint
from poclab.models.masks import task_mask
from poclab.models.slt import SLT
from poclab.pipelines.baselines import RetrievalIndex, retrieval
from poclab.pipelines.complete import Completer
from poclab.pipelines.engine import LossLog
from poclab.pipelines.retrieval_hint import TrainingHints
from poclab.pipelines.train_slt import SLTTrainConfig, initial_slt, train_slt
from poclab.pipelines.train_vae import train_vae
from test_checkpoint import small_config
from test_train import records, vae_settings, weights  # noqa: F401 (records is a fixture)


def test_training_hints_are_the_baselines_leave_one_out_picks():
    rng = np.random.default_rng(0)
    bank = rng.normal(size=(9, 64, 6)).astype(np.float32)
    index = RetrievalIndex(bank, tuple(f"s{i}" for i in range(9)))
    hints = TrainingHints(torch.from_numpy(bank), drop=0.0)
    rows = torch.tensor([0, 3, 3, 8, 5])
    masks = torch.from_numpy(np.stack([task_mask(t, 4, seed) for seed, t in
                                       enumerate(("Half", "Oct", "R50", "R25", "R75"))]))
    picks = hints.nearest(rows, masks)
    for b, row in enumerate(rows.tolist()):
        assert picks[b] != row  # never the query itself
        assert picks[b] == index.nearest(bank[row], masks[b].numpy(), exclude_id=f"s{row}")
    got = hints.hints(rows, masks, np.random.default_rng(1))
    assert torch.equal(got, torch.from_numpy(bank)[picks])


def test_training_hints_match_the_exact_search_when_latents_share_a_large_offset():
    # Latents far from zero but near each other, as the far-field tiles that most shapes share: an expansion of the
    # squared distance on the raw latents loses the differences to float32 rounding and picks farther shapes.
    rng = np.random.default_rng(1)
    bank = (10 + 0.01 * rng.normal(size=(400, 64, 8))).astype(np.float32)
    index = RetrievalIndex(bank, tuple(f"s{i}" for i in range(400)))
    rows = torch.arange(0, 400, 7)
    masks = torch.from_numpy(np.stack([task_mask("Half", 4, 0)] * len(rows)))
    picks = TrainingHints(torch.from_numpy(bank), drop=0.0).nearest(rows, masks)
    exact = [index.nearest(bank[row], masks[0].numpy(), exclude_id=f"s{row}") for row in rows.tolist()]
    assert picks.tolist() == exact


def test_dropped_hints_are_zero_and_seeded():
    bank = torch.randn(6, 64, 3) + 5  # no token is zero
    masks = torch.rand(40, 64) < 0.5
    rows = torch.arange(40) % 6
    a = TrainingHints(bank, drop=0.3).hints(rows, masks, np.random.default_rng(7))
    b = TrainingHints(bank, drop=0.3).hints(rows, masks, np.random.default_rng(7))
    dropped = (a == 0).flatten(1).all(dim=1)
    assert torch.equal(a, b) and 3 <= int(dropped.sum()) <= 25  # about 12 of 40
    assert not (a[~dropped] == 0).any()
    assert (TrainingHints(bank, drop=1.0).hints(rows, masks, np.random.default_rng(0)) == 0).all()
    with pytest.raises(Exception, match="at least 2"):
        TrainingHints(bank[:1])


def test_hint_input_starts_as_the_plain_slt_and_all_zero_hints_are_no_hint():
    config = small_config()
    torch.manual_seed(0)
    plain = SLT(config.slt).eval()
    hinted = SLT(replace(config.slt, retrieval_hint=True)).eval()
    missing, unexpected = hinted.load_state_dict(plain.state_dict(), strict=False)
    assert sorted(missing) == ["hint.given.bias", "hint.given.weight", "hint.unknown.bias", "hint.unknown.weight"]
    assert not unexpected
    tokens, mask = torch.randn(3, 64, config.slt.token_dim), torch.rand(3, 64) < 0.5
    hint = torch.randn(3, 64, config.slt.token_dim)
    with torch.no_grad():
        torch.testing.assert_close(hinted(tokens, mask, hint), plain(tokens, mask), atol=0, rtol=0)
        for parameter in hinted.hint.parameters():
            torch.nn.init.normal_(parameter)
        assert not torch.allclose(hinted(tokens, mask, hint), plain(tokens, mask), atol=1e-3)
        # the given tiles' hint goes through one map, the unknown tiles' through the other
        embedded = hinted.embed_hint(hint, mask)
        torch.testing.assert_close(embedded[mask], hinted.hint.unknown(hint[mask]))
        torch.testing.assert_close(embedded[~mask], hinted.hint.given(hint[~mask]))
        none = hint.clone()
        none[1] = 0  # example 1 has no hint: it gets the plain output, not the bias
        out = hinted(tokens, mask, none)
        torch.testing.assert_close(out[1], plain(tokens, mask)[1], atol=1e-6, rtol=0)
        torch.testing.assert_close(hinted(tokens, mask), plain(tokens, mask), atol=0, rtol=0)
    with pytest.raises(MaskError, match="takes no retrieval hint"):
        plain(tokens, mask, hint)
    with pytest.raises(MaskError, match="the tokens' shape"):
        hinted(tokens, mask, hint[:, :8])
    with pytest.raises(MaskError, match="must be a torch.Tensor"):
        hinted(tokens, mask, hint.numpy())
    with pytest.raises(MaskError, match="torch.float64 on cpu and this SLT torch.float32"):
        hinted(tokens, mask, hint.double())
    assert hinted.config.architecture()["retrieval_hint"] is True
    assert "retrieval_hint" not in plain.config.architecture()  # plain SLTs keep their recorded architecture


def test_training_with_hints_starts_from_a_plain_slt_learns_and_resumes_exactly(records, tmp_path):  # noqa: F811
    config = small_config()
    hinted_config = replace(config, slt=replace(config.slt, retrieval_hint=True))
    train_vae(config, records, tmp_path / "vae", vae_settings(steps=2), progress=False)
    vae, cache = tmp_path / "vae" / "pvae.pt", tmp_path / "cache"
    plain = SLTTrainConfig(steps=3, batch=2, lr=3e-3, warmup=1, log_every=1)
    train_slt(config, records, vae, tmp_path / "plain", plain, cache_dir=cache, progress=False)
    start = tmp_path / "plain" / "slt.pt"
    grown = initial_slt(start, hinted_config)
    assert grown.hint is not None and not any(p.any() for p in grown.hint.parameters())

    settings = SLTTrainConfig(steps=6, batch=2, lr=3e-3, warmup=1, log_every=1, init=str(start), hint_drop=0.5)
    train_slt(hinted_config, records, vae, tmp_path / "a", settings, cache_dir=cache, progress=False)
    saved = load_checkpoint(tmp_path / "a" / "slt.pt", "slt")
    assert saved.config.slt.retrieval_hint and saved.extra["train"]["hint_drop"] == 0.5
    assert saved.model.hint.unknown.weight.abs().sum() > 0  # the hint's maps learned something
    assert np.isfinite([row["loss"] for row in LossLog.read(tmp_path / "a" / "log.csv")]).all()
    train_slt(hinted_config, records, vae, tmp_path / "b", replace(settings, stop_at=3), cache_dir=cache,
              progress=False)
    train_slt(hinted_config, records, vae, tmp_path / "b", settings, cache_dir=cache, resume=True, progress=False)
    a, b = weights(tmp_path / "a" / "slt.pt", "slt"), weights(tmp_path / "b" / "slt.pt", "slt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert "hint_drop" not in load_checkpoint(start, "slt").extra["train"]  # plain runs record what they did
    again = initial_slt(tmp_path / "a" / "slt.pt", hinted_config)  # a hinted SLT starts a hinted one as it is
    assert all(torch.equal(v, a[k]) for k, v in again.state_dict().items())
    with pytest.raises(CheckpointError, match=r"retrieval_hint True \(preset: False\).*add --retrieval-hint"):
        initial_slt(tmp_path / "a" / "slt.pt", config)
    with pytest.raises(DatasetError, match="at least 2 training shapes"):  # refused before the run directory
        train_slt(hinted_config, records[:1], vae, tmp_path / "one", settings, cache_dir=cache, progress=False)
    assert not (tmp_path / "one").exists()

    # --hint-only: the hint's maps learn, every other weight stays the init's (no-hint outputs exactly the plain's)
    only = replace(settings, hint_only=True, hint_drop=0.0)
    train_slt(hinted_config, records, vae, tmp_path / "only", only, cache_dir=cache, progress=False)
    trained, init = weights(tmp_path / "only" / "slt.pt", "slt"), weights(start, "slt")
    assert all(torch.equal(trained[k], init[k]) for k in init)
    assert any(trained[k].any() for k in trained if k.startswith("hint."))
    assert load_checkpoint(tmp_path / "only" / "slt.pt", "slt").extra["train"]["hint_only"] is True
    with pytest.raises(ConfigError, match="needs retrieval_hint"):
        train_slt(config, records, vae, tmp_path / "x", only, cache_dir=cache, progress=False)
    with pytest.raises(ConfigError, match="give --init"):
        SLTTrainConfig(hint_only=True)


def hinted_completer() -> Completer:
    plain = small_completer()
    slt = SLT(replace(plain.config.slt, retrieval_hint=True))
    slt.load_state_dict(plain.slt.state_dict(), strict=False)
    with torch.no_grad():
        torch.nn.init.normal_(slt.hint.unknown.weight, std=0.5)
        torch.nn.init.normal_(slt.hint.given.weight, std=0.5)
    return Completer(plain.pvae, slt, replace(plain.config, slt=slt.config))


def test_completion_reads_the_retrieval_baselines_pick_as_its_hint():
    completer = hinted_completer()
    shapes = [(f"s{i}", sphere_grid(32, r)) for i, r in enumerate((0.3, 0.45, 0.6))]
    index = RetrievalIndex.from_grids(completer, shapes, progress=False)
    query, mask = sphere_grid(32, 0.47), task_mask("Half", 4)
    picked = retrieval(completer, index, query, mask).retrieved_id
    with_hints = completer.with_hints(index)
    tokens = completer.encode_grid(query, which=~mask)
    mask_t = torch.from_numpy(mask)[None]
    expected = index.tokens[index.shape_ids.index(picked)]
    with torch.no_grad():
        reference = completer.slt(tokens[None], mask_t, torch.from_numpy(expected)[None])[0]
    torch.testing.assert_close(with_hints.predict_tokens(tokens, mask), reference, atol=0, rtol=0)
    assert not torch.allclose(with_hints.predict_tokens(tokens, mask), completer.predict_tokens(tokens, mask))
    # leave-one-out as the baseline does: excluding the pick gives another hint
    excluded = with_hints.predict_tokens(tokens, mask, exclude_id=picked)
    assert not torch.allclose(excluded, reference)
    r1, r2 = with_hints.complete(query, mask), with_hints.complete(query, mask)
    assert np.array_equal(r1.sdf, r2.sdf)  # same input, same output


def test_evaluation_never_hints_a_shape_with_itself(monkeypatch):
    # Scored on the very shapes the index holds, every hint must come from another one (exclude_id=shape.id).
    from types import SimpleNamespace

    from poclab.pipelines.evaluate import EvaluationConfig, evaluate

    completer = hinted_completer()
    grids = [(f"s{i}", sphere_grid(32, r)) for i, r in enumerate((0.3, 0.45, 0.6))]
    index = RetrievalIndex.from_grids(completer, grids, progress=False)
    picks = []
    nearest = RetrievalIndex.nearest

    def spy(self, tokens, mask, exclude_id=None):
        j = nearest(self, tokens, mask, exclude_id)
        picks.append((exclude_id, self.shape_ids[j]))
        return j

    monkeypatch.setattr(RetrievalIndex, "nearest", spy)
    shapes = [SimpleNamespace(id=i, category="vase", sdf=sdf) for i, sdf in grids]
    evaluate(completer.with_hints(index), shapes, EvaluationConfig(tasks=("half", "oct"), points=200,
                                                                   baselines=False), progress=False)
    assert [query for query, _ in picks] == ["s0", "s0", "s1", "s1", "s2", "s2"]
    assert all(query != pick for query, pick in picks)


def test_hints_need_an_slt_that_takes_them_and_the_torch_runtime():
    plain = small_completer()
    index = RetrievalIndex(np.ones((2, 64, plain.config.slt.token_dim), np.float32), ("a", "b"))
    with pytest.raises(ConfigError, match="takes no retrieval hint"):
        plain.with_hints(index)
    with pytest.raises(ConfigError, match="torch runtime only"):
        Completer(plain.pvae, hinted_completer().slt, hinted_completer().config, runtime="onnx", hints=index)


def test_cli_evaluate_and_complete_give_a_hinted_slt_its_hints(tmp_path, capsys):
    import json

    from poclab.cli import main
    from poclab.data.dataset import build_dataset
    from poclab.data.dataset import ShapeDataset
    from poclab.geometry.sdf import save_sdf_npz
    from poclab.models.checkpoint import save_checkpoint

    root = build_dataset(tmp_path / "ds", count=4, resolution=32, categories=("vase", "mug"),
                         splits=(0.5, 0.0, 0.5), progress=False)
    completer = hinted_completer()
    ball, half = sphere_grid(32, 0.5), task_mask("Half", 4)
    shapes = [(r.id, r.sdf) for r in ShapeDataset(root, "train")]
    # the decoder centred on the hinted completion of the ball, so that it has a surface to write
    with_surface(completer.with_hints(RetrievalIndex.from_grids(completer, shapes, progress=False)), ball, half)
    pvae = save_checkpoint(tmp_path / "pvae.pt", completer.pvae, completer.config, kind="pvae")
    slt = save_checkpoint(tmp_path / "slt.pt", completer.slt, completer.config, kind="slt")
    plain = save_checkpoint(tmp_path / "plain.pt", small_completer().slt, small_completer().config, kind="slt")
    common = ["evaluate", "--data", str(root), "--vae", str(pvae), "--split", "test", "--tasks", "Half",
              "--points", "300", "--limit", "1", "--json"]
    assert main([*common, "--checkpoint", str(slt), "--no-baselines"]) == 0  # hints without the baseline rows
    out = capsys.readouterr()
    report = json.loads(out.out)
    assert report["hint_data"] == str(root) and [r["method"] for r in report["rows"]][2] == "SLT"
    assert "reads retrieval hints (not the paper's model)" in out.err
    assert main([*common, "--checkpoint", str(slt), "--no-baselines", "--runtime", "onnx"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["hint_data"] is None and "runs without them here" in out.err
    assert main([*common, "--checkpoint", str(slt), "--no-baselines", "--no-hint"]) == 0
    without = json.loads(capsys.readouterr().out)
    assert without["hint_data"] is None
    slt_row = [r for r in report["rows"] if r["method"] == "SLT"][0]
    assert [r for r in without["rows"] if r["method"] == "SLT"][0]["metrics"] != slt_row["metrics"]  # hints used
    assert main(["evaluate", "--data", str(root), "--vae", str(pvae), "--vae-only", "--no-hint"]) == 2
    assert "runs no SLT; drop --no-hint" in capsys.readouterr().err
    assert main([*common, "--checkpoint", str(plain), "--no-baselines"]) == 0
    assert json.loads(capsys.readouterr().out)["hint_data"] is None
    assert main([*common, "--checkpoint", str(plain), "--no-hint"]) == 2
    assert "this SLT takes none; drop --no-hint" in capsys.readouterr().err

    grid = tmp_path / "ball.npz"
    save_sdf_npz(grid, ball)
    run = ["complete", str(grid), "--task", "half", "--vae", str(pvae), "--no-metrics", "--json"]
    assert main([*run, "--checkpoint", str(slt), "--hint-data", str(root), "-o", str(tmp_path / "a.obj")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["hint_shapes"] == len(shapes) and not report["warnings"]
    assert main([*run, "--checkpoint", str(slt), "-o", str(tmp_path / "c.obj")]) == 0  # no hints, and it says so
    out = capsys.readouterr()
    assert json.loads(out.out)["hint_shapes"] is None and "completes without them here" in out.err
    onnx = [*run, "--checkpoint", str(slt), "--hint-data", str(root), "--runtime", "onnx"]
    assert main([*onnx, "-o", str(tmp_path / "d.obj")]) == 2
    err = capsys.readouterr().err
    assert "torch runtime only" in err and "reading the latents" not in err  # refused before the index is read
    assert main([*run, "--checkpoint", str(plain), "--hint-data", str(root), "-o", str(tmp_path / "b.obj")]) == 2
    assert "this SLT takes none; drop --hint-data" in capsys.readouterr().err


def test_runs_saved_before_the_hint_existed_still_resume_and_a_hinted_run_needs_its_config(records, tmp_path):  # noqa: F811,E501
    config = small_config()
    hinted_config = replace(config, slt=replace(config.slt, retrieval_hint=True))
    train_vae(config, records, tmp_path / "vae", vae_settings(steps=1), progress=False)
    vae, cache = tmp_path / "vae" / "pvae.pt", tmp_path / "cache"
    settings = SLTTrainConfig(steps=3, batch=2, lr=3e-3, warmup=1, log_every=1)
    train_slt(config, records, vae, tmp_path / "old", replace(settings, stop_at=1), cache_dir=cache, progress=False)
    path = tmp_path / "old" / "checkpoint.pt"
    payload = torch.load(path, map_location="cpu", weights_only=True)
    del payload["config"]["slt"]["retrieval_hint"]  # as a checkpoint written before the field was
    torch.save(payload, path)
    train_slt(config, records, vae, tmp_path / "old", settings, cache_dir=cache, resume=True, progress=False)
    assert load_checkpoint(tmp_path / "old" / "slt.pt", "slt").step == 3
    with pytest.raises(CheckpointError, match=r"slt\.retrieval_hint: False -> True"):
        train_slt(hinted_config, records, vae, tmp_path / "old", replace(settings, steps=4), cache_dir=cache,
                  resume=True, progress=False)
