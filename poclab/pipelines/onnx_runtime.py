"""Inference on ONNX Runtime: the same P-VAE and SLT, with their weights, run by a faster engine on a CPU.

A completion encodes a few dozen 16^3 tiles, runs the SLT once on 64 tokens and decodes the unknown tiles. Those
are small operations: in PyTorch their per-operation overhead, its products of 64-row matrices and its 3D
convolutions of few channels set the time. ONNX Runtime runs the exported graphs with fused operators (MatMul +
Add, LayerNorm, convolution + activation, ...) on its own MLAS kernels. On the 2-core machines of the model card
the SLT takes about 0.65 of PyTorch's time and the P-VAE decoder about a third (``poclab bench`` prints both
runtimes).

- :class:`OnnxSLT` is called like :class:`~poclab.models.slt.SLT`: (tokens [B, T, D], mask [B, T]) -> [B, T, D].
  Its graph is for one shape, [1, T, D]: with a fixed batch size the reshapes are constants, a tenth faster than a
  graph whose batch size is free; a batch runs shape by shape.
- :class:`OnnxPVAE` has the P-VAE's inference methods, ``encode_tiles`` (tiles -> posterior means as tokens) and
  ``decode_tokens`` (tokens -> tiles), so :mod:`poclab.models.grid_codes` takes it in place of a
  :class:`~poclab.models.pvae.PVAE`. Training and AutoDecoder refinement need gradients and stay in PyTorch.

Each module is exported once with ``torch.onnx.export`` (its ``dynamo`` exporter, torch 2.5 or newer) and cached
under ``$POCLAB_CACHE/onnx`` (default ``~/.cache/poclab/onnx``), named by a hash of the model's configuration,
its weights and the graph's input shapes, so later calls only load it; a cached file that cannot be read is
exported again. Outputs agree with PyTorch's to float32 rounding (tests hold them to 1e-4) and are the same bit
for bit from call to call at a fixed thread count. Sessions do not spin between calls: a spinning session would
take 5% off the SLT's own time but slows whatever runs next on the same cores (the P-VAE decode, by a quarter).

Needs the optional extra ``onnx`` (``pip install -e ".[onnx]"``: onnxruntime to run the graphs, onnx and onnxscript
to export them); without it, building either class raises :class:`RuntimeUnavailableError` saying what to install.
"""

from __future__ import annotations

import contextlib
import copy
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
from torch import nn

from poclab.data.dataset import cache_root
from poclab.errors import PoclabError
from poclab.models.pvae import PVAE, latents_from_tokens, tokens_from_latents
from poclab.models.slt import SLT, check_tokens_and_mask

RUNTIMES = ("torch", "onnx")  # engines of a completion's inference (Completer, poclab complete --runtime)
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
        self.session = exported_session(slt, example, "slt", batch_free=False, threads=threads, cache_dir=cache_dir)

    def __call__(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        check_tokens_and_mask(tokens, mask, self.config)
        tokens = np.ascontiguousarray(tokens.detach().numpy(), np.float32)
        mask = np.ascontiguousarray(mask.numpy())
        shapes = [self.session.run(tokens[i : i + 1], mask[i : i + 1]) for i in range(len(tokens))]  # one at a time
        return torch.from_numpy(np.concatenate(shapes))  # [B, T, D]


class OnnxPVAE:
    """The P-VAE's inference passes on ONNX Runtime, with :class:`~poclab.models.pvae.PVAE`'s signatures.

    Args: as :class:`OnnxSLT`'s, for a trained P-VAE (run in eval mode: BatchNorm uses its running statistics).
    """

    def __init__(self, pvae: PVAE, threads: int | None = None, cache_dir: str | os.PathLike | None = None) -> None:
        self.config = pvae.config
        p, d = self.config.tile_size, self.config.token_dim
        self.encoder = exported_session(_PosteriorMeans(pvae), (torch.zeros(2, 1, p, p, p),), "pvae-encoder",
                                        batch_free=True, threads=threads, cache_dir=cache_dir)
        self.decoder = exported_session(_TokenDecoder(pvae), (torch.zeros(2, d),), "pvae-decoder",
                                        batch_free=True, threads=threads, cache_dir=cache_dir)

    def encode_tiles(self, tiles: np.ndarray | torch.Tensor, batch_size: int = 64) -> torch.Tensor:
        """Tiles [T, p, p, p] (tile-normalized SDF) -> posterior means as tokens [T, C * 8], float32."""
        tiles = np.asarray(tiles.numpy() if torch.is_tensor(tiles) else tiles, np.float32)
        means = [self.encoder.run(np.ascontiguousarray(tiles[s : s + batch_size, None]))
                 for s in range(0, len(tiles), batch_size)]  # [b, 1, p, p, p] -> [b, C * 8]
        return torch.from_numpy(np.concatenate(means) if means else np.zeros((0, self.config.token_dim), np.float32))

    def decode_tokens(self, tokens: torch.Tensor, batch_size: int = 64) -> torch.Tensor:
        """Tokens [T, C * 8] -> tiles [T, p, p, p] (tile-normalized SDF), float32."""
        tokens = np.asarray(tokens.detach().numpy(), np.float32)
        p = self.config.tile_size
        tiles = [self.decoder.run(np.ascontiguousarray(tokens[s : s + batch_size]))
                 for s in range(0, len(tokens), batch_size)]
        return torch.from_numpy(np.concatenate(tiles) if tiles else np.zeros((0, p, p, p), np.float32))


class _PosteriorMeans(nn.Module):
    """tiles [B, 1, p, p, p] -> tokens [B, C * 8]: what ``PVAE.encode_tiles`` computes for one batch."""

    def __init__(self, pvae: PVAE) -> None:
        super().__init__()
        self.pvae = pvae

    def forward(self, tiles: torch.Tensor) -> torch.Tensor:
        return tokens_from_latents(self.pvae.encode(tiles).mode())


class _TokenDecoder(nn.Module):
    """tokens [B, C * 8] -> tiles [B, p, p, p]: what ``PVAE.decode_tokens`` computes for one batch."""

    def __init__(self, pvae: PVAE) -> None:
        super().__init__()
        self.pvae = pvae

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.pvae.decode(latents_from_tokens(tokens, self.pvae.config.latent_channels))[:, 0]


class Session:
    """One ONNX Runtime session over an exported graph: ``run(*arrays)`` -> its single output as a numpy array."""

    def __init__(self, path: Path, threads: int) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # see the module docstring
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.names = [node.name for node in self.session.get_inputs()]
        self.path = path
        self.threads = threads

    def run(self, *arrays: np.ndarray) -> np.ndarray:
        (output,) = self.session.run(None, dict(zip(self.names, arrays)))
        return output


def exported_session(
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    name: str,
    batch_free: bool,
    threads: int | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> Session:
    """A session over ``module``'s graph for inputs shaped like ``example``, exported on first use, then cached.

    ``batch_free`` leaves the first dimension of every input free (``example`` must then have a batch of 2 or more,
    so the exporter does not specialize on 1).

    Raises:
        RuntimeUnavailableError: onnxruntime, onnx or onnxscript is missing, torch is older than 2.5, or the export
            failed.
    """
    _require_modules()
    directory = Path(cache_dir) if cache_dir is not None else cache_root() / "onnx"
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}-{graph_key(module, example, batch_free)}.onnx"
    threads = threads or torch.get_num_threads()
    if path.exists():
        try:
            return Session(path, threads)
        except Exception:  # a cached file that ONNX Runtime cannot read (damaged or foreign): export it again
            path.unlink()
    export_graph(module, example, path, batch_free)
    return Session(path, threads)


def graph_key(module: nn.Module, example: tuple[torch.Tensor, ...], batch_free: bool) -> str:
    """16 hex digits of SHA-256 over the module's type, its configuration (a ``config`` attribute of it or of the model
    it wraps), its weights' bytes, the example inputs' shapes and dtypes, ``batch_free`` and :data:`GRAPH_FORMAT`."""
    config = getattr(module, "config", None) or getattr(getattr(module, "pvae", None), "config", None)
    identity = {"type": type(module).__name__, "config": repr(config), "format": GRAPH_FORMAT,
                "inputs": [[list(t.shape), str(t.dtype)] for t in example], "batch_free": batch_free}
    digest = hashlib.sha256(json.dumps(identity).encode())
    for key, tensor in module.state_dict().items():
        digest.update(key.encode())
        digest.update(tensor.detach().to(torch.float32).contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def export_graph(module: nn.Module, example: tuple[torch.Tensor, ...], path: Path, batch_free: bool) -> Path:
    """Export an eval-mode float32 copy of ``module`` to a self-contained ONNX file at ``path``, atomically.

    The exporter's progress lines and warnings are kept off the terminal: a command's ``--json`` output is stdout.

    Raises:
        RuntimeUnavailableError: the exporter failed (its message in one line; the cause is chained).
    """
    module = copy.deepcopy(module).float().eval()  # dropout off, BatchNorm on its running statistics
    dynamic = tuple({0: torch.export.Dim("batch", min=1)} for _ in example) if batch_free else None
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        quiet = contextlib.redirect_stdout(io.StringIO())
        with torch.no_grad(), warnings.catch_warnings(), quiet, _quiet_logger("torch.onnx"):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(module, example, dynamic_shapes=dynamic, dynamo=True, verbose=False)
            program.save(tmp, external_data=False)
        os.replace(tmp, path)
    except Exception as exc:  # an exporter that cannot handle this torch or model: one line, not its traceback
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise RuntimeUnavailableError(
            f"exporting to ONNX failed ({type(exc).__name__}: {first}); use the torch runtime"
        ) from exc
    finally:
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
    for module_name in ("onnxruntime", "onnx", "onnxscript"):
        try:
            __import__(module_name)
        except ImportError:
            missing.append(module_name)
    if missing:
        raise RuntimeUnavailableError(
            f"the ONNX runtime needs {', '.join(missing)}; install them with pip install -e \".[onnx]\" "
            "or use the torch runtime"
        )
    if tuple(int(part) for part in torch.__version__.split(".")[:2]) < (2, 5):
        raise RuntimeUnavailableError(
            f"exporting to ONNX needs torch 2.5 or newer (this is {torch.__version__}); "
            "upgrade torch or use the torch runtime"
        )
