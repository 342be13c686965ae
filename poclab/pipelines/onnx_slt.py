"""The SLT's forward pass run by ONNX Runtime: the same network and weights, a faster engine for one shape on a CPU.

A completion runs the SLT once, on one shape: 64 tokens of width 256 for the tiny preset, about 500 MFLOP in some
60 small operations. At that size PyTorch's per-operation overhead and its products of 64-row matrices set the
time. ONNX Runtime runs the exported graph with fused operators (MatMul + Add, LayerNorm, ...) on its own MLAS
kernels; on the 2-core machines of the model card it takes about 0.65 of PyTorch's time (``poclab bench`` prints
both). The graph is exported for one shape, [1, T, D]: with a fixed batch size its reshapes are constants, which
saves a tenth of the time over a graph whose batch size is free; a batch runs shape by shape. The session's
threads do not spin between calls: spinning would take 5% off the SLT's own time but slows the P-VAE decode that
runs next in a completion by a quarter, because both want the same cores.

:func:`onnx_slt` exports an SLT once with ``torch.onnx.export`` (its ``dynamo`` exporter, torch 2.5 or newer) and
caches the graph under ``$POCLAB_CACHE/onnx`` (default ``~/.cache/poclab/onnx``), named by a hash of the
configuration and the weights, so later calls only load it. Its outputs agree with the PyTorch model's to float32
rounding (tests hold them to 1e-4 on tokens of size about 5), and are the same bit for bit from call to call at
a fixed thread count. It takes [B, T, D] tokens and a [B, T] mask, as :class:`SLT` does.

Needs the optional extra ``onnx`` (``pip install -e ".[onnx]"``: onnxruntime to run the graph, onnx and onnxscript
to export it); without it, :func:`onnx_slt` raises :class:`RuntimeUnavailableError` saying what to install.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from poclab.data.dataset import cache_root
from poclab.errors import PoclabError
from poclab.models.slt import SLT, check_tokens_and_mask

RUNTIMES = ("torch", "onnx")  # engines that run the SLT's forward pass (Completer, poclab complete --runtime)
GRAPH_FORMAT = 2  # part of every cached graph's name: bump it when the export below changes


class RuntimeUnavailableError(PoclabError):
    """ONNX Runtime (or the exporter it needs) is not installed, or this torch cannot export."""


class OnnxSLT:
    """An ONNX Runtime session over an exported SLT, called like the SLT: (tokens [B, T, D], mask [B, T]) -> [B, T, D].

    Build it with :func:`onnx_slt`. ``threads`` is the session's intra-op thread count (fixed when it is built).
    """

    def __init__(self, path: Path, slt: SLT, threads: int) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # see the module docstring
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.config = slt.config
        self.path = path
        self.threads = threads

    def __call__(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        check_tokens_and_mask(tokens, mask, self.config)
        tokens = np.ascontiguousarray(tokens.detach().numpy(), np.float32)
        mask = np.ascontiguousarray(mask.numpy())
        shapes = [self.session.run(None, {"tokens": tokens[i : i + 1], "mask": mask[i : i + 1]})[0]
                  for i in range(len(tokens))]  # the graph is for one shape at a time
        return torch.from_numpy(np.concatenate(shapes))  # [B, T, D]


def onnx_slt(slt: SLT, threads: int | None = None, cache_dir: str | os.PathLike | None = None) -> OnnxSLT:
    """``slt`` run by ONNX Runtime, exported on first use and then loaded from the cache.

    Args:
        slt: a trained SLT (its weights at this moment are exported; later changes to them are not seen).
        threads: ONNX Runtime's intra-op threads; default ``torch.get_num_threads()``.
        cache_dir: where exported graphs live; default ``$POCLAB_CACHE/onnx``.

    Raises:
        RuntimeUnavailableError: onnxruntime, onnx or onnxscript is missing, torch is older than 2.5, or the export
            failed.
    """
    _require_modules()
    directory = Path(cache_dir) if cache_dir is not None else cache_root() / "onnx"
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"slt-{graph_key(slt)}.onnx"
    threads = threads or torch.get_num_threads()
    if path.exists():
        try:
            return OnnxSLT(path, slt, threads)
        except Exception:  # a cached file that ONNX Runtime cannot read (damaged or foreign): export it again
            path.unlink()
    export_slt(slt, path)
    return OnnxSLT(path, slt, threads)


def graph_key(slt: SLT) -> str:
    """16 hex digits of SHA-256 over the SLT's configuration, its weights' bytes and :data:`GRAPH_FORMAT`."""
    digest = hashlib.sha256(json.dumps({"config": repr(slt.config), "format": GRAPH_FORMAT}).encode())
    for name, tensor in slt.state_dict().items():
        digest.update(name.encode())
        digest.update(tensor.detach().to(torch.float32).contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def export_slt(slt: SLT, path: Path) -> Path:
    """Export ``slt`` (eval mode, float32, one shape: [1, T, D]) to a self-contained ONNX file at ``path``, atomically.

    The exporter's progress lines and warnings are kept off the terminal: a command's ``--json`` output is stdout.

    Raises:
        RuntimeUnavailableError: the exporter failed (its message in one line; the cause is chained).
    """
    config = slt.config
    tokens = torch.zeros(1, config.n_tokens, config.token_dim)
    mask = torch.zeros(1, config.n_tokens, dtype=torch.bool)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    was_training = slt.training
    slt.eval()  # dropout off: the graph is the inference pass
    try:
        quiet = contextlib.redirect_stdout(io.StringIO())
        with torch.no_grad(), warnings.catch_warnings(), quiet, _quiet_logger("torch.onnx"):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                slt, (tokens, mask), input_names=["tokens", "mask"], output_names=["predicted"], dynamo=True,
                verbose=False,
            )
            program.save(tmp, external_data=False)
        os.replace(tmp, path)
    except Exception as exc:  # an exporter that cannot handle this torch or model: one line, not its traceback
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise RuntimeUnavailableError(
            f"exporting the SLT to ONNX failed ({type(exc).__name__}: {first}); use the torch runtime"
        ) from exc
    finally:
        slt.train(was_training)
        Path(tmp).unlink(missing_ok=True)
    return path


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


def _require_modules() -> None:
    missing = []
    for name in ("onnxruntime", "onnx", "onnxscript"):
        try:
            __import__(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise RuntimeUnavailableError(
            f"the ONNX runtime needs {', '.join(missing)}; install them with pip install -e \".[onnx]\" "
            "or use the torch runtime"
        )
    if tuple(int(part) for part in torch.__version__.split(".")[:2]) < (2, 5):
        raise RuntimeUnavailableError(
            f"exporting the SLT to ONNX needs torch 2.5 or newer (this is {torch.__version__}); "
            "upgrade torch or use the torch runtime"
        )
