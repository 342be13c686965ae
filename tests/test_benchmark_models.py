"""Model benchmark plumbing (no timing asserts): stage names, the report's shape, the printed summary."""

from __future__ import annotations

import json
import types
from pathlib import Path

import numpy as np
import torch

from completion_helpers import small_completer, sphere_grid
from poclab.geometry.grid import cell_centers
from poclab.bench import models as benchmark_models
from poclab.bench.models import bench_tiny, benchmark_shape, format_report, median_ms


def test_benchmark_shape_is_a_sphere_with_a_box():
    sdf = benchmark_shape(32)
    c = cell_centers(32)
    assert sdf.shape == (32, 32, 32) and sdf.dtype == np.float32
    i = int(np.argmin(np.abs(c)))
    assert sdf[i, int(np.argmin(np.abs(c + 0.2))), i] < -0.45  # sphere centre at y = -0.2, radius 0.5
    assert sdf[0, 0, 0] > 0 and sdf[i, int(np.argmin(np.abs(c - 0.6))), i] < 0  # inside the box on top


def test_median_ms_calls_the_function_repeats_plus_warmup():
    calls = []
    assert median_ms(lambda: calls.append(1), repeats=4, warmup=2) >= 0 and len(calls) == 6


def test_bench_tiny_report_and_summary(tmp_path, monkeypatch):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path))  # the exported ONNX graph goes there
    report = bench_tiny(small_completer(), repeats=1)
    assert set(report["median_ms"]) == {"encode", "slt", "decode", "decode_all_tiles", "marching_cubes",
                                        "encode_slt_decode", "end_to_end",
                                        "slt_onnx", "encode_slt_decode_onnx",
                                        "slt_onnx_int8", "encode_slt_decode_onnx_int8"}
    assert set(report["median_cpu_ms"]) == set(report["median_ms"])
    assert all(value > 0 for value in report["median_ms"].values())
    assert report["onnx_unavailable"] is None  # the dev extra installs ONNX Runtime
    assert set(report["targets_ms"]) == set(report["meets_targets"]) == {
        "slt", "encode_slt_decode", "slt_onnx", "encode_slt_decode_onnx", "slt_onnx_int8", "encode_slt_decode_onnx_int8"}
    for name in ("slt_onnx", "slt_onnx_int8"):
        assert report["meets_targets"][name] == (report["median_ms"][name] <= 5.0)
    assert report["slt_one_thread_ms"] > 0
    assert report["given_tiles"] == 32 and report["autoregressive_ms"] > 0
    paper = {"weights": "random", "slt_forward_ms": 1.0, "paper_gpu_ms": 8.6}
    text = format_report({"tiny": report | {"weights": "random"}, "paper": paper, "threads": 2})
    assert "slt, 1 thread" in text and "autoregressive" in text and "random" in text and "slt_onnx_int8" in text
    versions = {"torch": "2.99", "onnxruntime": None, "processor": None}
    text = format_report({"tiny": report | {"weights": "random"}, "paper": paper, "threads": 2, "versions": versions})
    assert text.splitlines()[0] == "torch 2.99, onnxruntime not installed, processor unknown"


def test_bench_says_why_there_are_no_onnx_rows(monkeypatch):
    def unavailable(self, runtime):
        raise benchmark_models.RuntimeUnavailableError("the ONNX runtime needs onnxruntime")

    monkeypatch.setattr(benchmark_models.Completer, "with_runtime", unavailable)
    report = bench_tiny(small_completer(), repeats=1)
    assert "slt_onnx" not in report["median_ms"] and set(report["targets_ms"]) == {"slt", "encode_slt_decode"}
    paper = {"weights": "random", "slt_forward_ms": 1.0, "paper_gpu_ms": 8.6}
    text = format_report({"tiny": report | {"weights": "random"}, "paper": paper, "threads": 2})
    assert "no ONNX Runtime rows: the ONNX runtime needs onnxruntime" in text


def test_run_benchmark_prints_json(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path))
    monkeypatch.setattr(benchmark_models.Completer, "random", staticmethod(lambda preset="tiny": small_completer()))
    monkeypatch.setattr(benchmark_models, "default_checkpoint", lambda kind: Path("/nonexistent/tiny.pt"))
    monkeypatch.setattr(benchmark_models, "bench_paper_slt", lambda repeats: {"slt_forward_ms": 1.0})
    args = types.SimpleNamespace(json=True, checkpoint=None, vae=None, repeats=1)
    assert benchmark_models.run_benchmark(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["tiny"]["weights"].startswith("random") and report["paper"] == {"slt_forward_ms": 1.0}
    assert report["versions"]["torch"] == torch.__version__ and report["versions"]["onnxruntime"]


def test_the_paper_size_slt_runs_a_forward_pass_on_the_cpu():
    # The real thing, not patched out: 0.5 B random parameters (2 GB), one pass over 64 tokens of 4096 numbers.
    from poclab.models.config import ModelConfig
    from poclab.models.slt import SLT

    with torch.device("meta"):
        expected = sum(p.numel() for p in SLT(ModelConfig.preset("paper").slt).parameters())
    report = benchmark_models.bench_paper_slt(repeats=1)
    assert report["preset"] == "paper" and report["parameters"] == expected > 500_000_000
    assert 0 < report["slt_forward_ms"] < 600_000


def test_bench_sampler_reports_its_three_timings_against_the_targets():
    from poclab.bench.sampling import bench_sampler, format_sampler
    from poclab.complete.sampling import SampledCompleter
    from poclab.complete.sampling_settings import SamplingSettings
    from poclab.models.sampler import FlowSampler

    completer = small_completer()
    sampled = SampledCompleter(completer, FlowSampler.from_slt(completer.slt), SamplingSettings(steps=2))
    report = bench_sampler(sampled, repeats=1)
    assert set(report["median_ms"]) == {"sample_tokens_1", "sample_tokens_5", "five_samples_end_to_end"}
    assert all(value > 0 for value in report["median_ms"].values()) and report["steps"] == 2
    assert report["meets_targets"]["sample_tokens_1"] == (report["median_ms"]["sample_tokens_1"] <= 100.0)
    assert report["meets_targets"]["five_samples_end_to_end"] == (
        report["median_ms"]["five_samples_end_to_end"] <= 1000.0)
    text = "\n".join(format_sampler(report))
    assert "2 Euler steps" in text and "five_samples_end_to_end" in text
    assert report["oversample"] == SamplingSettings().oversample and "candidates per kept" in text
    from poclab.complete.retrieval_index import RetrievalIndex

    balls = [(f"ball{i}", sphere_grid(32, 0.3 + 0.1 * i)) for i in range(4)]
    started = bench_sampler(sampled, repeats=1,
                            neighbours=RetrievalIndex.from_grids(completer, balls, progress=False))
    assert started["median_ms"]["five_samples_neighbour_starts"] > 0
    assert started["meets_targets"]["five_samples_neighbour_starts"] == (
        started["median_ms"]["five_samples_neighbour_starts"] <= 1000.0)
