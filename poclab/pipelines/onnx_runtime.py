"""The SLT's forward pass on ONNX Runtime: the same network and weights, run by a faster engine on a CPU.

A completion runs the SLT once, on one shape: 64 tokens of width 256 for the tiny preset, about 500 MFLOP in some
60 small operations. At that size PyTorch's per-operation overhead and its products of 64-row matrices set the
time. ONNX Runtime runs the exported graph with fused operators (MatMul + Add, LayerNorm, ...) on its own MLAS
kernels; on the 2-core machines of the model card it takes about 0.65 of PyTorch's time (``poclab bench`` prints
both). :class:`OnnxSLT` is called like :class:`~poclab.models.slt.SLT`: (tokens [B, T, D], mask [B, T]) ->
[B, T, D]. Its graph is for one shape, [1, T, D]: with a fixed batch size the reshapes are constants, a tenth
faster than a graph whose batch size is free; a batch runs shape by shape.

The P-VAE stays in PyTorch: its encoder and decoder on ONNX Runtime (the same export, batch size free) were no
faster there, 72-108 ms against 55-84 ms to encode the 32 given tiles of a Half task and 53-69 ms against
58-84 ms to decode the other 32.

The SLT is exported once with ``torch.onnx.export`` (its ``dynamo`` exporter, torch 2.5 or newer) and cached
under ``$POCLAB_CACHE/onnx`` (default ``~/.cache/poclab/onnx``), named by a hash of the model's configuration,
its weights and the graph's input shapes, so later calls only load it (onnx and onnxscript, which take seconds
to import, are imported only to export); a cached file that cannot be read is exported again. Outputs agree with
PyTorch's to float32 rounding (tests hold them to 1e-4) and are the same bit for bit from call to call at a fixed
thread count. A session's threads spin while a call runs and stop when it ends (``session.force_spinning_stop``):
spinning takes a tenth off the SLT's time (6.5 against 7.3 ms, medians of 8 rounds), but threads left spinning
after the call would slow what runs next on the same cores (the P-VAE decode, by a quarter).

Needs the optional extra ``onnx`` (``pip install -e ".[onnx]"``: onnxruntime to run the graphs, onnx and onnxscript
to export them); without them, :class:`OnnxSLT` raises :class:`RuntimeUnavailableError` saying what to install.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import importlib
import io
import json
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from poclab.atomic import atomic_write
from poclab.data.dataset import cache_root
from poclab.errors import PoclabError
from poclab.models.slt import SLT, check_tokens_and_mask

RUNTIMES = ("torch", "onnx")  # engines of the SLT's forward pass (Completer, poclab complete --runtime)
GRAPH_FORMAT = 3  # part of every cached graph's name: bump it when an export below changes


class RuntimeUnavailableError(PoclabError):
    """ONNX Runtime (or the exporter it needs) is not installed, this torch cannot export, or the export failed."""


class OnnxSLT:
    """The SLT on ONNX Runtime, called like the SLT: (tokens [B, T, D], mask [B, T] bool) -> tokens [B, T, D].

    Args:
        slt: a trained SLT (its weights at this moment are exported; later changes to them are not seen).
        threads: ONNX Runtime's intra-op threads; default ``torch.get_num_threads()``.
        cache_dir: where exported graphs live; default ``$POCLAB_CACHE/onnx``.
    """

    def __init__(self, slt: SLT, threads: int | None = None, cache_dir: str | os.PathLike | None = None) -> None:
        self.config = slt.config
        example = (torch.zeros(1, self.config.n_tokens, self.config.token_dim),
                   torch.zeros(1, self.config.n_tokens, dtype=torch.bool))
        self.session = exported_session(slt, example, "slt", threads=threads, cache_dir=cache_dir)

    def __call__(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        check_tokens_and_mask(tokens, mask, self.config)
        tokens = np.ascontiguousarray(tokens.detach().numpy(), np.float32)
        mask = np.ascontiguousarray(mask.numpy())
        shapes = [self.session.run(tokens[i : i + 1], mask[i : i + 1]) for i in range(len(tokens))]  # one at a time
        return torch.from_numpy(np.concatenate(shapes))  # [B, T, D]


class Session:
    """One ONNX Runtime session over an exported graph: ``run(*arrays)`` -> its single output as a numpy array."""

    def __init__(self, path: Path, threads: int) -> None:
        onnxruntime = _import("onnxruntime")

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "1")  # see the module docstring
        options.add_session_config_entry("session.force_spinning_stop", "1")
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.names = [node.name for node in self.session.get_inputs()]
        self.path = path

    def run(self, *arrays: np.ndarray) -> np.ndarray:
        (output,) = self.session.run(None, dict(zip(self.names, arrays)))
        return output


def exported_session(
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    name: str,
    threads: int | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> Session:
    """A session over ``module``'s graph for inputs of exactly ``example``'s shapes, exported on first use, then
    cached.

    Raises:
        RuntimeUnavailableError: onnxruntime, onnx or onnxscript is missing, torch is older than 2.5, or the export
            failed.
    """
    _import("onnxruntime")
    directory = Path(cache_dir) if cache_dir is not None else cache_root() / "onnx"
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}-{graph_key(module, example)}.onnx"
    threads = threads or torch.get_num_threads()
    if path.exists():
        try:
            return Session(path, threads)
        except Exception:  # a cached file that ONNX Runtime cannot read (damaged or foreign): export it again
            path.unlink()
    export_graph(module, example, path)
    return Session(path, threads)


def graph_key(module: nn.Module, example: tuple[torch.Tensor, ...]) -> str:
    """16 hex digits of SHA-256 over the module's type, its ``config`` (if it has one), its weights' bytes, the
    example inputs' shapes and dtypes and :data:`GRAPH_FORMAT`."""
    config = getattr(module, "config", None)
    identity = {"type": type(module).__name__, "config": repr(config), "format": GRAPH_FORMAT,
                "inputs": [[list(t.shape), str(t.dtype)] for t in example]}
    digest = hashlib.sha256(json.dumps(identity).encode())
    for key, tensor in module.state_dict().items():
        digest.update(key.encode())
        digest.update(tensor.detach().to(torch.float32).contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def export_graph(module: nn.Module, example: tuple[torch.Tensor, ...], path: Path) -> Path:
    """Export an eval-mode float32 copy of ``module`` to a self-contained ONNX file at ``path``, atomically.

    The exporter's progress lines and warnings are kept off the terminal: a command's ``--json`` output is stdout.

    A graph is one protobuf, at most 2 GB: the tiny SLT's is 15 MB, the paper preset's (2.2 GB) does not fit.

    Raises:
        RuntimeUnavailableError: onnx or onnxscript is missing, torch is older than 2.5, or the exporter failed
            (its message in one line; the cause is chained).
    """
    _import("onnx")
    _import("onnxscript")
    if tuple(int(part) for part in torch.__version__.split(".")[:2]) < (2, 5):
        raise RuntimeUnavailableError(
            f"exporting to ONNX needs torch 2.5 or newer (this is {torch.__version__}); "
            "upgrade torch or use the torch runtime"
        )
    module = copy.deepcopy(module).float().eval()  # dropout off, BatchNorm on its running statistics
    try:
        quiet = contextlib.redirect_stdout(io.StringIO())
        with torch.no_grad(), warnings.catch_warnings(), quiet, _quiet_logger("torch.onnx"):
            warnings.simplefilter("ignore")
            graph = torch.onnx.export(module, example, dynamo=True, verbose=False).model_proto.SerializeToString()
    except Exception as exc:  # an exporter that cannot handle this torch or model: one line, not its traceback
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise RuntimeUnavailableError(
            f"exporting to ONNX failed ({type(exc).__name__}: {first}); use the torch runtime"
        ) from exc
    return atomic_write(path, lambda handle: handle.write(graph))


@contextlib.contextmanager
def _quiet_logger(logger_name: str):
    """Only errors from ``logger_name`` while the block runs (the exporter logs what it skips, e.g. torchvision ops)."""
    logger = logging.getLogger(logger_name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _import(module_name: str):
    """The module, or RuntimeUnavailableError saying how to install the ``onnx`` extra."""
    try:
        return importlib.import_module(module_name)
    except ImportError:
        raise RuntimeUnavailableError(
            f"the ONNX runtime needs {module_name}; install it with pip install -e \".[onnx]\" "
            "or use the torch runtime"
        ) from None
