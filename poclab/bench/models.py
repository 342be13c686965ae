"""``poclab bench`` (model): latency of the completion pipeline, the SLT against an autoregressive baseline, and the
paper-size SLT on the CPU.

What is timed (median over ``repeats`` runs, milliseconds of wall clock, with the process CPU time beside it; one
shape at a time, batch 1, ``torch.no_grad``):

- the tiny preset's stages on the Half task of an analytic shape (a sphere with a box on top, an N^3 grid):
  P-VAE encode of the given tiles, one SLT forward pass, P-VAE decode as a completion does it (the unknown tiles
  only, when the given ones keep their SDF, the default; ``decode_all_tiles`` times all 64, the work of the other
  ``keep_given`` settings), marching cubes of that completed grid, encode + SLT + decode as one
  :meth:`Completer.complete_grid` call, and the whole :meth:`Completer.complete` call end to end;
- the autoregressive baseline of the same size (:mod:`poclab.models.autoregressive`), which generates the tokens one
  by one (one forward per token), and its ratio to the SLT's single pass;
- the same SLT forward pass and encode + SLT + decode with the SLT on ONNX Runtime (``slt_onnx``,
  ``encode_slt_decode_onnx``; :mod:`poclab.complete.onnx_runtime`), and on its 8-bit graph (``slt_onnx_int8``,
  ``encode_slt_decode_onnx_int8``), when the ``onnx`` extra is installed (the report says why not otherwise);
- the paper preset's SLT forward pass (64 tokens of 4096 numbers, width 2048, 20 layers). Its weights are random:
  latency does not depend on the values of the weights, and the output says so.

Targets for the tiny preset on 2 CPU cores: SLT forward <= 5 ms, encode + SLT + decode <= 150 ms per shape, with
each runtime.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from typing import Any

import torch

from poclab.bench.timing import benchmark_shape, median_ms, timed
from poclab.models.autoregressive import AutoregressiveTransformer
from poclab.models.checkpoint import default_checkpoint
from poclab.models.config import ModelConfig
from poclab.models.masks import task_mask
from poclab.models.slt import SLT
from poclab.complete.completer import Completer
from poclab.complete.onnx_runtime import RuntimeUnavailableError
from poclab.complete.shape_input import surface_mesh

TARGET_SLT_MS = 5.0
TARGET_ENCODE_SLT_DECODE_MS = 150.0


def bench_tiny(completer: Completer, repeats: int) -> dict[str, Any]:
    """Stage latencies of one completion (Half task) and the autoregressive comparison, in milliseconds."""
    config = completer.config
    sdf = benchmark_shape(config.resolution)
    mask = task_mask("half", config.tiles_per_axis)
    tokens = completer.encode_grid(sdf, which=~mask)
    predicted = completer.predict_tokens(tokens, mask)
    completed = completer.decode_keeping_given(predicted, sdf, mask)  # the grid a completion meshes
    measured = {
        "encode": timed(lambda: completer.encode_grid(sdf, which=~mask), repeats),
        "slt": timed(lambda: completer.predict_tokens(tokens, mask), repeats * 5),
        "decode": timed(lambda: completer.decode_keeping_given(predicted, sdf, mask), repeats),
        "decode_all_tiles": timed(lambda: completer.decode_tokens(predicted), repeats),
        "marching_cubes": timed(lambda: surface_mesh(completed), repeats),
        # the three stages timed as one call, as a completion runs them (not a sum of medians)
        "encode_slt_decode": timed(lambda: completer.complete_grid(sdf, mask), repeats),
        "end_to_end": timed(lambda: completer.complete(sdf, mask), repeats),
    }
    onnx_note, timed_suffixes = None, []
    for runtime in ("onnx", "onnx-int8"):
        suffix = "_" + runtime.replace("-", "_")  # the rows slt_onnx, encode_slt_decode_onnx_int8, ...
        try:
            fast = completer.with_runtime(runtime)
        except RuntimeUnavailableError as exc:
            onnx_note = str(exc)
            break
        measured["slt" + suffix] = timed(lambda: fast.predict_tokens(tokens, mask), repeats * 5)
        measured["encode_slt_decode" + suffix] = timed(lambda: fast.complete_grid(sdf, mask), repeats)
        timed_suffixes.append(suffix)
    stages = {name: wall for name, (wall, _) in measured.items()}
    targets = {"slt": TARGET_SLT_MS, "encode_slt_decode": TARGET_ENCODE_SLT_DECODE_MS}
    targets |= {name + suffix: target for name, target in targets.items() for suffix in timed_suffixes}
    # With two threads on a busy machine, each op waits for a descheduled worker thread; one thread shows the cost.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        slt_one_thread = median_ms(lambda: completer.predict_tokens(tokens, mask), repeats * 5)
    finally:
        torch.set_num_threads(threads)

    autoregressive = AutoregressiveTransformer(completer.slt.config).eval()  # the size of the SLT timed
    with torch.no_grad():
        ar_ms = median_ms(lambda: autoregressive.generate(config.n_tokens), max(1, repeats // 2))
    return {
        "preset": config.name,
        "resolution": config.resolution,
        "given_tiles": int((~mask).sum()),
        "median_ms": stages,
        "median_cpu_ms": {name: cpu for name, (_, cpu) in measured.items()},
        "slt_one_thread_ms": slt_one_thread,
        "targets_ms": targets,
        "meets_targets": {name: stages[name] <= target for name, target in targets.items()},
        "onnx_unavailable": onnx_note,
        "autoregressive_ms": ar_ms,
        "autoregressive_over_slt": round(ar_ms / stages["slt"], 1),
    }


def bench_paper_slt(repeats: int) -> dict[str, Any]:
    """One paper-size SLT forward pass (random weights) on 64 random tokens, in milliseconds."""
    config = ModelConfig.preset("paper")
    torch.manual_seed(0)
    slt = SLT(config.slt).eval()
    generator = torch.Generator().manual_seed(0)
    tokens = torch.randn(1, config.n_tokens, config.slt.token_dim, generator=generator)
    mask = torch.from_numpy(task_mask("half", config.tiles_per_axis))[None]
    with torch.no_grad():
        forward_ms = median_ms(lambda: slt(tokens, mask), repeats)
    return {
        "preset": "paper",
        "weights": "random (latency does not depend on weight values)",
        "parameters": sum(p.numel() for p in slt.parameters()),
        "slt_forward_ms": forward_ms,
        "paper_gpu_ms": 8.6,  # the paper's inference time at 128^3 on a GPU (its Table 1)
    }


def run_benchmark(args) -> int:
    """Entry point of ``poclab bench`` (model): ``args.checkpoint`` (an SLT checkpoint, its P-VAE from
    ``args.vae`` or the shipped one), ``args.repeats``, ``args.json``. Prints a summary or JSON; returns 0."""
    repeats = max(1, int(getattr(args, "repeats", None) or 10))
    slt_path = getattr(args, "checkpoint", None)
    if slt_path is None and not default_checkpoint("slt").is_file():
        completer, weights = Completer.random("tiny"), "random (no shipped tiny weights found)"
    else:
        completer = Completer.from_checkpoints(getattr(args, "vae", None), slt_path)
        weights = "trained"
    # stderr, so that --json stays one object on stdout; each part takes a while, so the user is told what runs
    print(f"bench: the tiny models, median of {repeats} runs per stage (the autoregressive baseline is the slow "
          "one) ...", file=sys.stderr, flush=True)
    report = {
        "tiny": bench_tiny(completer, repeats) | {"weights": weights},
        "threads": torch.get_num_threads(),
        "load_average_1min": round(os.getloadavg()[0], 2),  # other work on the machine slows every number
        "versions": _versions(),  # the engines behind the numbers
    }
    sampler_path = getattr(args, "sampler", None)
    if sampler_path is not None or default_checkpoint("sampler").is_file():
        from poclab.bench.sampling import bench_sampler
        from poclab.complete.sampling import SampledCompleter

        neighbours = None
        if getattr(args, "neighbours", None) is not None:
            from poclab.complete.retrieval_index import RetrievalIndex

            neighbours = RetrievalIndex.from_training_split(completer, args.neighbours)
        print("bench: sampled completions with the flow sampler ...", file=sys.stderr, flush=True)
        report["sampler"] = bench_sampler(SampledCompleter.over(completer, sampler_path), repeats, neighbours)
    print("bench: one forward pass of the paper-size SLT on this CPU (random weights, about 2 GB) ...",
          file=sys.stderr, flush=True)
    report["paper"] = bench_paper_slt(max(1, min(repeats, 3)))
    if getattr(args, "json", False):
        print(json.dumps(report, indent=2))
    else:
        print(format_report(report))
    return 0


def _versions() -> dict[str, str | None]:
    """Versions of torch and ONNX Runtime (None where it is not installed), and the processor's name."""
    try:
        import onnxruntime

        onnx_version = onnxruntime.__version__
    except ImportError:
        onnx_version = None
    return {"torch": torch.__version__, "onnxruntime": onnx_version, "processor": _processor_name()}


def _processor_name() -> str | None:
    """The CPU's model name: Linux's /proc/cpuinfo (``platform.processor()`` is empty there), else platform's."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def format_report(report: dict[str, Any]) -> str:
    """A few aligned lines for a terminal."""
    tiny, paper = report["tiny"], report["paper"]
    lines = [f"tiny preset, Half task, median ms per shape (weights: {tiny['weights']}; {report['threads']} threads; "
             f"load average {report.get('load_average_1min')}):"]
    versions = report.get("versions")
    if versions:
        lines.insert(0, f"torch {versions['torch']}, onnxruntime {versions['onnxruntime'] or 'not installed'}, "
                        f"processor {versions['processor'] or 'unknown'}")
    for name, value in tiny["median_ms"].items():
        target = tiny["targets_ms"].get(name)
        cpu = tiny["median_cpu_ms"].get(name)
        cpu_text = "" if cpu is None else f"  cpu {cpu:10.3f}"
        verdict = "" if target is None else f"  (target <= {target:g}: {'ok' if value <= target else 'MISSED'})"
        lines.append(f"  {name:<24}{value:>10.3f}{cpu_text}{verdict}")
    lines.append(f"  {'slt, 1 thread':<24}{tiny['slt_one_thread_ms']:>10.3f}")
    if tiny.get("onnx_unavailable"):
        lines.append(f"  (no ONNX Runtime rows: {tiny['onnx_unavailable']})")
    lines.append(f"  {'autoregressive':<24}{tiny['autoregressive_ms']:>10.3f}  "
                 f"({tiny['autoregressive_over_slt']}x the SLT's single pass)")
    if "sampler" in report:
        from poclab.bench.sampling import format_sampler

        lines += format_sampler(report["sampler"])
    lines.append(f"paper preset SLT forward, weights: {paper['weights']}: {paper['slt_forward_ms']:.1f} ms on CPU "
                 f"(paper: {paper['paper_gpu_ms']} ms on a GPU)")
    return "\n".join(lines)
