"""The SLT's forward pass on ONNX Runtime: the same network and weights, run by a faster engine on a CPU.

A completion runs the SLT once, on one shape: 64 tokens of width 256 for the tiny preset, about 500 MFLOP in some
60 small operations. At that size PyTorch's per-operation overhead and its products of 64-row matrices set the
time. ONNX Runtime runs the exported graph with fused operators (MatMul + Add, LayerNorm, ...) on its own MLAS
kernels and takes a good deal less time (``poclab bench`` prints both; measured in ``docs/performance.md``).
:class:`OnnxSLT` is called like :class:`~poclab.models.slt.SLT`: (tokens [B, T, D], mask [B, T]) -> [B, T, D]. Its
graph is for one shape, [1, T, D]: with a fixed batch size the reshapes are constants, which runs faster than a
graph whose batch size is free; a batch runs shape by shape.

The P-VAE stays in PyTorch: its encoder and decoder on ONNX Runtime (the same export, batch size free) are no
faster than in PyTorch (``docs/performance.md``).

The graph is the SLT's with its token embedding folded (:class:`FoldedTokenEmbedding`: the token map and the linear
down as one product), the same function with a tenth fewer multiply-adds and so a shorter forward pass.

The SLT is exported once with ``torch.onnx.export`` (its ``dynamo`` exporter, torch 2.5 or newer) and cached
under ``$POCLAB_CACHE/onnx`` (default ``~/.cache/poclab/onnx``), named by a hash of the model's configuration,
its weights and the graph's input shapes, so later calls only load it (onnx and onnxscript, which take seconds
to import, are imported only to export); a cached file that cannot be read is exported again. Outputs agree with
PyTorch's to float32 rounding (tests hold them to 1e-4) and are the same bit for bit from call to call at a fixed
thread count. A session's threads spin while a call runs and stop when it ends (``session.force_spinning_stop``):
spinning spares the worker threads a wake-up at every one of the graph's small operators, but threads left spinning
after the call would compete for the cores with what runs next (the P-VAE decode) and slow it.

``"onnx-int8"`` runs the same graph with the weight products of the transformer's layers in 8-bit integers
(:func:`quantize_graph`: dynamic quantization, the weights per output channel ahead of time, the activations per
call), faster again than the float32 graph. Its outputs are close to PyTorch's but not the same to rounding; the
model card measures what that does to the evaluation table.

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
from poclab.models.slt import SLT, TokenEmbedding, check_tokens_and_mask

RUNTIMES = ("torch", "onnx", "onnx-int8")  # engines of the SLT's forward pass (Completer, poclab complete --runtime)
GRAPH_FORMAT = 3  # part of every cached graph's name: bump it when an export or the quantization below changes


class FoldedTokenEmbedding(nn.Module):
    """A :class:`TokenEmbedding` with its two linear maps folded into one, for inference: [B, T, D] -> [B, T, width].

    With ``down``'s weight split as [W1 | W2] over the token and position halves of its input,
    ``down([token(x); p_t]) = W1 (Wt x + bt) + W2 p_t + bd = (W1 Wt) x + c_t``: one D -> width product and a
    constant per tile position ``c_t = W1 bt + W2 p_t + bd``, instead of a D -> D and a 2D -> width product. At the
    tiny preset that is a tenth of the SLT's multiply-adds. The same function up to float32 rounding (the fold is
    computed in float64); not for training, whose gradients need the two maps.
    """

    def __init__(self, embed: TokenEmbedding) -> None:
        super().__init__()
        d = embed.token.in_features
        w_token, b_token = embed.token.weight.double(), embed.token.bias.double()  # [D, D], [D]
        w_down, b_down = embed.down.weight.double(), embed.down.bias.double()  # [width, 2D], [width]
        w1, w2 = w_down[:, :d], w_down[:, d:]  # [width, D] each
        dtype = embed.down.weight.dtype
        self.register_buffer("weight", (w1 @ w_token).to(dtype).detach())  # [width, D]
        bias = b_token @ w1.T + embed.position.double() @ w2.T + b_down  # [T, width]
        self.register_buffer("bias", bias.to(dtype).detach())

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        t = tokens.shape[1]
        return tokens @ self.weight.T + self.bias[:t]  # [B, T, width]


def folded_for_inference(model: "SLT") -> "SLT":
    """An eval-mode copy of ``model`` whose token embedding is folded (:class:`FoldedTokenEmbedding`): the same
    outputs up to float32 rounding, a tenth fewer multiply-adds. For exported graphs; not trainable."""
    folded = copy.deepcopy(model).eval()
    folded.embed = FoldedTokenEmbedding(model.embed)
    return folded



class RuntimeUnavailableError(PoclabError):
    """ONNX Runtime (or the exporter it needs) is not installed, this torch cannot export, or the export failed."""


class OnnxSLT:
    """The SLT on ONNX Runtime, called like the SLT: (tokens [B, T, D], mask [B, T] bool) -> tokens [B, T, D].

    Args:
        slt: a trained SLT (its weights at this moment are exported; later changes to them are not seen).
        threads: ONNX Runtime's intra-op threads; default ``torch.get_num_threads()``.
        cache_dir: where exported graphs live; default ``$POCLAB_CACHE/onnx``.
        int8: run the 8-bit graph of :func:`quantize_graph` instead of the float32 one.
    """

    def __init__(self, slt: SLT, threads: int | None = None, cache_dir: str | os.PathLike | None = None,
                 int8: bool = False) -> None:
        self.config = slt.config
        self.int8 = int8
        example = (torch.zeros(1, self.config.n_tokens, self.config.token_dim),
                   torch.zeros(1, self.config.n_tokens, dtype=torch.bool))
        # the graph of the folded SLT: the same function, a tenth fewer multiply-adds (FoldedTokenEmbedding)
        self.session = exported_session(folded_for_inference(slt), example, "slt", threads=threads,
                                        cache_dir=cache_dir, int8=int8)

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
    int8: bool = False,
) -> Session:
    """A session over ``module``'s graph for inputs of exactly ``example``'s shapes, exported on first use, then
    cached; with ``int8``, over that graph quantized by :func:`quantize_graph` (cached beside it).

    Raises:
        RuntimeUnavailableError: onnxruntime, onnx or onnxscript is missing, torch is older than 2.5, or the export
            failed.
    """
    _import("onnxruntime")
    directory = Path(cache_dir) if cache_dir is not None else cache_root() / "onnx"
    directory.mkdir(parents=True, exist_ok=True)
    key = graph_key(module, example)
    float_path = directory / f"{name}-{key}.onnx"
    path = directory / f"{name}-int8-{key}.onnx" if int8 else float_path
    threads = threads or torch.get_num_threads()
    session = _cached_session(path, threads)
    if session is not None:
        return session
    # the int8 graph is made from the float32 one, so that is exported (or repaired) first when it is not cached
    if not int8 or _cached_session(float_path, threads) is None:
        export_graph(module, example, float_path)
    if int8:
        quantize_graph(float_path, path)
    return Session(path, threads)


def _cached_session(path: Path, threads: int) -> Session | None:
    """A session over the cached graph at ``path``; None when there is none, or when ONNX Runtime cannot read it
    (damaged or foreign: it is removed, to be made again)."""
    if not path.exists():
        return None
    try:
        return Session(path, threads)
    except Exception:
        path.unlink()
        return None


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


def quantize_graph(source: Path, target: Path) -> Path:
    """Write ``source``'s graph with its weight products in 8-bit integers to ``target``, atomically.

    Dynamic quantization (``onnxruntime.quantization.quantize_dynamic``): each weight matrix of a product (MatMul,
    and Gemm, which it splits into MatMul and Add) is stored as int8 with a scale per output channel; each call
    quantizes that product's input to uint8 with one scale computed from its values, multiplies in integers and
    scales back to float32. Only the transformer's layers are quantized; left in float32, because quantizing them
    costs more accuracy than it saves time:

    - the products of two activations (the attention's Q K^T and its weighted sum of V), which have no weights;
    - the first and the last weight product, those before the layers and after them (in the SLT's graph the
      folded token embedding and the linear up): their inputs or outputs are the P-VAE's latents themselves, so
      rounding there moves the predicted tokens directly; quantizing them too would change the unknown tokens
      markedly more for a small saving.

    ``reduce_range`` keeps the weights to 7 bits: without AVX-VNNI, ONNX Runtime multiplies uint8 by int8 with
    ``vpmaddubsw``, whose 16-bit sums of two products can saturate with full-range weights, and a saturated sum
    changes the outputs far more than the lost bit does. uint8 weights cannot saturate but run slower. The model
    card measures what the int8 graph does to the evaluation table.

    Raises:
        RuntimeUnavailableError: onnx or onnxruntime's quantization tools are missing, or quantization failed.
    """
    onnx = _import("onnx")
    quantization = _import("onnxruntime.quantization")
    model = onnx.load(str(source))
    weights = {initializer.name for initializer in model.graph.initializer}
    products = [node for node in model.graph.node if node.op_type == "MatMul"]  # in topological order
    of_weights = [node.name for node in products if any(name in weights for name in node.input)]
    # the SLT's weight products in graph order: the folded token embedding, then in_proj (a MatMul), out_proj (a
    # Gemm), linear1 and linear2 of each layer, then the linear up
    keep_float = [node.name for node in products if node.name not in of_weights] + of_weights[:1] + of_weights[-1:]
    scratch = target.with_name(f".{target.name}.{os.getpid()}.quantizing")
    try:
        with warnings.catch_warnings(), _quiet_logger(""):  # its advice to pre-process goes to the root logger
            warnings.simplefilter("ignore")
            quantization.quantize_dynamic(
                str(source), str(scratch), weight_type=quantization.QuantType.QInt8, per_channel=True,
                reduce_range=True, nodes_to_exclude=keep_float,
            )
        graph = scratch.read_bytes()
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise RuntimeUnavailableError(
            f"quantizing the ONNX graph failed ({type(exc).__name__}: {first}); use the onnx or torch runtime"
        ) from exc
    finally:
        scratch.unlink(missing_ok=True)
    return atomic_write(target, lambda handle: handle.write(graph))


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
