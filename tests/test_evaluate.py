"""Evaluation: aggregation (mean of category means), the paper rows, the table, and a small end-to-end run."""

from __future__ import annotations

import json
import math
import types

import pytest

from completion_helpers import small_completer, sphere_grid, with_surface
from poclab.errors import MaskError
from poclab.geometry.metrics import iou
from poclab.models.masks import task_mask
from poclab.complete.retrieval_index import RetrievalIndex
from poclab.evaluate.evaluation import (
    PAPER_COMPLETION, TABLE_METRICS, EvaluationConfig, aggregate, evaluate, mask_seed,
)
from poclab.complete.shape_input import partial_sdf


def _score(category, value):
    metrics = {m: value for m in TABLE_METRICS}
    metrics["in"] = 100.0 * value  # compute_metrics reports IN in percent
    return dict(shape_id="x", category=category, method="SLT", task="half", metrics=metrics)


def test_rows_are_means_of_category_means_and_in_is_a_fraction():
    scores = [_score("a", 0.1), _score("a", 0.2), _score("a", 0.3), _score("b", 0.9)]
    rows = aggregate(scores, ["half"])
    slt, paper = rows
    assert slt.method == "SLT" and slt.n_shapes == 4 and paper.method == "paper"
    for name in TABLE_METRICS:
        assert slt.metrics[name] == pytest.approx((0.2 + 0.9) / 2)  # not the plain mean 0.375
    assert slt.per_category["a"]["f1"] == pytest.approx(0.2)
    assert paper.metrics["f1"] == PAPER_COMPLETION["half"]["f1"] and paper.metrics["uhd"] is None
    assert slt.median_cd == pytest.approx((0.2 + 0.3) / 2) and paper.median_cd is None  # pooled over shapes
    # an empty completion (CD inf) sets the mean to inf but moves the median only by one place
    rows = aggregate(scores + [_score("b", math.inf)], ["half"])
    assert rows[0].metrics["cd"] == math.inf and rows[0].median_cd == pytest.approx(0.3)


def test_paper_numbers_have_every_task_and_metric():
    assert set(PAPER_COMPLETION) == {"half", "oct", "r25", "r50", "r75"}
    assert all(set(row) == set(TABLE_METRICS) - {"uhd", "tmd"} for row in PAPER_COMPLETION.values())  # no samples
    # F1 falls as less is given (R75 > R50 > R25), as in the paper's table
    assert PAPER_COMPLETION["r75"]["f1"] > PAPER_COMPLETION["r50"]["f1"] > PAPER_COMPLETION["r25"]["f1"]


def test_unknown_task_is_a_mask_error():
    with pytest.raises(MaskError, match="half"):
        EvaluationConfig(tasks=("quarter",))


def test_cli_checks_limit_and_output_before_the_work(tmp_path, capsys):
    from poclab.cli import main

    for argv, expected in ((["--limit", "0"], "--limit must be positive"),
                           (["-o", str(tmp_path)], "is a directory; give a file name")):
        assert main(["evaluate", "--vae", str(tmp_path / "absent.pt"), *argv]) == 2  # the P-VAE is never read
        err = capsys.readouterr().err.strip()
        assert err.startswith("poclab: error: ") and expected in err and "\n" not in err


def test_mask_seeds_differ_per_shape_and_repeat():
    assert mask_seed(0, 1) == mask_seed(0, 1) != mask_seed(0, 2)


def test_evaluate_end_to_end_small():
    shapes = [types.SimpleNamespace(id=f"s{i}", category=cat, sdf=sphere_grid(32, r, (0.0, 0.1 * i, 0.0)))
              for i, (cat, r) in enumerate((("ball", 0.5), ("ball", 0.6), ("blob", 0.45)))]
    completer = with_surface(small_completer(), shapes[0].sdf, task_mask("Half", 4))
    index = RetrievalIndex.from_grids(completer, [(s.id, s.sdf) for s in shapes], progress=False)
    config = EvaluationConfig(tasks=("half",), points=400)
    report = evaluate(completer, shapes, config, retrieval_index=index, progress=False)

    methods = [(r.method, r.task) for r in report.rows]
    assert methods == [("P-VAE recon", "recon"), ("paper", "recon"),
                       ("SLT", "half"), ("input only", "half"), ("retrieval", "half"), ("paper", "half")]
    assert len(report.shapes) == 3 * (1 + 3)
    # the input-only IoU of each shape is the IoU of its partial grid, computed directly
    for s in shapes:
        row = next(x for x in report.shapes if x["shape_id"] == s.id and x["method"] == "input only"
                   and x["task"] == "half")
        assert row["metrics"]["iou"] == pytest.approx(iou(partial_sdf(s.sdf, task_mask("Half", 4), 8), s.sdf))
    input_half = next(r for r in report.rows if r.method == "input only" and r.task == "half")
    per_shape = {s.id: next(x["metrics"]["iou"] for x in report.shapes if x["shape_id"] == s.id
                            and x["method"] == "input only" and x["task"] == "half") for s in shapes}
    assert input_half.metrics["iou"] == pytest.approx(((per_shape["s0"] + per_shape["s1"]) / 2 + per_shape["s2"]) / 2)
    assert input_half.metrics["uhd"] is not None and 0 <= input_half.metrics["iou"] < 1

    table = report.format_table()
    assert "paper" in table and "0.8468" in table and "P-VAE recon" in table and "CD MEDIAN" in table
    slt_half = next(r for r in report.rows if r.method == "SLT" and r.task == "half")
    shape_cds = sorted(x["metrics"]["cd"] for x in report.shapes if x["method"] == "SLT" and x["task"] == "half")
    assert slt_half.median_cd == pytest.approx(shape_cds[1])  # three shapes: the middle one
    assert json.loads(json.dumps(report.to_json()))["rows"][0]["method"] == "P-VAE recon"
    again = evaluate(completer, shapes[2:], config, retrieval_index=index, progress=False)
    assert again.to_json()["shapes"] == [x for x in report.to_json()["shapes"] if x["shape_id"] == "s2"]


def test_cli_evaluate_on_a_small_data_set(tmp_path, capsys):
    from completion_helpers import save_small_models
    from poclab.cli import main
    from poclab.data.dataset import build_dataset

    root = build_dataset(tmp_path / "ds", count=4, resolution=32, categories=("vase", "mug"),
                         splits=(0.5, 0.0, 0.5), progress=False)
    pvae, slt = save_small_models(tmp_path)
    out = tmp_path / "table.json"
    code = main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--split", "test",
                 "--tasks", "Half", "--points", "300", "--limit", "1", "-o", str(out)])
    assert code == 0
    table = capsys.readouterr().out
    assert "input only" in table and "retrieval" in table and "0.7466" in table
    report = json.loads(out.read_text())
    assert [r["method"] for r in report["rows"]] == ["P-VAE recon", "paper", "SLT", "input only", "retrieval",
                                                      "paper"]
    assert report["retrieval_data"] == str(root)
    assert (root / "cache").is_dir()  # the retrieval index went through the latent cache

    code = main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--split", "test",
                 "--tasks", "Half", "--points", "300", "--limit", "1", "--no-baselines", "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["method"] for r in report["rows"]] == ["P-VAE recon", "paper", "SLT", "paper"]
    assert report["retrieval_data"] is None

    assert main(["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt),
                 "--tasks", "quarter"]) == 2
    assert "unknown task" in capsys.readouterr().err


def test_cli_retrieval_searches_the_data_set_it_is_given_and_notes_another(tmp_path, capsys):
    from completion_helpers import small_completer
    from poclab.cli import main
    from poclab.data.dataset import ShapeDataset, build_dataset
    from poclab.models.checkpoint import save_checkpoint
    from poclab.train.cache_keys import dataset_fingerprint

    settings = dict(resolution=32, categories=("vase", "mug"), splits=(0.5, 0.0, 0.5), progress=False)
    small, large = build_dataset(tmp_path / "small", count=4, **settings), build_dataset(tmp_path / "large", count=8,
                                                                                          **settings)
    learned = list(ShapeDataset(large, "train"))
    completer = small_completer(0)
    pvae = save_checkpoint(tmp_path / "pvae.pt", completer.pvae, completer.config, kind="pvae")
    slt = save_checkpoint(tmp_path / "slt.pt", completer.slt, completer.config, kind="slt",
                          extra={"train_shapes": len(learned), "train_data_sha256": dataset_fingerprint(learned)})
    common = ["evaluate", "--data", str(small), "--vae", str(pvae), "--checkpoint", str(slt), "--split", "test",
              "--tasks", "Half", "--points", "300", "--limit", "1", "--json"]

    assert main(common) == 0
    out = capsys.readouterr()
    searched = len(ShapeDataset(small, "train"))
    assert json.loads(out.out)["retrieval_shapes"] == searched and searched != len(learned)
    assert f"retrieval searches the {searched} training shapes of {small}, while the SLT learned from {len(learned)}" \
        in out.err

    # as many shapes as the SLT learned from, but other bytes (what a rebuild on another machine can give)
    rebuilt = save_checkpoint(tmp_path / "slt-rebuilt.pt", completer.slt, completer.config, kind="slt",
                              extra={"train_shapes": len(learned), "train_data_sha256": "0" * 64})
    assert main([*common, "--checkpoint", str(rebuilt), "--retrieval-data", str(large)]) == 0
    assert "as many as the SLT learned from, but not the same bytes" in capsys.readouterr().err

    assert main([*common, "--retrieval-data", str(large)]) == 0
    out = capsys.readouterr()
    report = json.loads(out.out)
    assert report["retrieval_shapes"] == len(learned) and report["retrieval_data"] == str(large)
    assert "note:" not in out.err

    assert main([*common, "--retrieval-data", str(tmp_path / "absent")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main([*common, "--retrieval-data", str(large), "--no-baselines"]) == 2  # nothing would search it
    assert "which --no-baselines leaves out; drop one of them" in capsys.readouterr().err


def test_cli_vae_only_needs_no_slt_checkpoint(tmp_path, capsys):
    from completion_helpers import save_small_models
    from poclab.cli import main
    from poclab.data.dataset import build_dataset

    root = build_dataset(tmp_path / "ds", count=2, resolution=32, categories=("vase",), splits=(0.5, 0.0, 0.5),
                         progress=False)
    pvae, _ = save_small_models(tmp_path)
    out = tmp_path / "recon.json"
    for unused in (["--checkpoint", str(tmp_path / "absent.pt")], ["--runtime", "onnx"],
                   ["--retrieval-data", str(root)]):  # the SLT's and retrieval's: refused
        assert main(["evaluate", "--data", str(root), "--vae", str(pvae), "--vae-only", *unused]) == 2
        err = capsys.readouterr().err
        assert f"without the SLT; drop {unused[0]}, or drop --vae-only" in err and len(err.splitlines()) == 1
    code = main(["evaluate", "--data", str(root), "--vae", str(pvae), "--vae-only", "--points", "300", "-o", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert [r["method"] for r in report["rows"]][0] == "P-VAE recon"
    assert "SLT" not in [r["method"] for r in report["rows"]]


def test_cli_bar_checks_the_report_and_fails_when_a_check_is_missed(tmp_path, capsys):
    from completion_helpers import save_small_models
    from poclab.cli import main
    from poclab.data.dataset import build_dataset, open_split

    root = build_dataset(tmp_path / "ds", count=4, resolution=32, categories=("vase", "mug"),
                         splits=(0.5, 0.0, 0.5), progress=False)
    pvae, slt = save_small_models(tmp_path)
    common = ["evaluate", "--data", str(root), "--vae", str(pvae), "--checkpoint", str(slt), "--split", "test",
              "--tasks", "half", "--points", "300", "--limit", "1", "--bar"]
    code = main([*common, "--json"])
    captured = capsys.readouterr()
    bar = json.loads(captured.out)["quality_bar"]
    assert bar["retrieval_shapes"] == len(list(open_split(root, "train", 32))) > 0
    half_checks = [c for c in bar["checks"] if c["criterion"].startswith("half ")]
    assert len(half_checks) == 5 and all(c["met"] is not None for c in half_checks)
    assert bar["measured"] == 2 + 5  # the recon floors and Half's checks; the other tasks were not evaluated
    # untrained models miss something (the floors at least): status 1 and the missed checks on stderr
    assert bar["missed"] and code == 1 and "quality bar:" in captured.err
    assert main([*common, "--no-baselines"]) == 1
    text = capsys.readouterr().out
    assert "half SLT CD < retrieval" in text and "not measured" in text
