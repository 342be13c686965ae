"""The SLT on ONNX Runtime against the PyTorch model: same outputs, stable from call to call, a cached export that
survives damage, and a clear error without the runtime."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from completion_helpers import small_completer, sphere_grid
from poclab.cli.complete_cmd import RUNTIMES as CLI_RUNTIMES
from poclab.errors import ConfigError, MaskError
from poclab.models.config import SLTConfig
from poclab.models.masks import task_mask
from poclab.complete.onnx_runtime import folded_for_inference
from poclab.models.slt import SLT
from poclab.complete import onnx_runtime as onnx_module
from poclab.complete.completer import Completer
from poclab.complete.onnx_runtime import RUNTIMES, OnnxSLT, RuntimeUnavailableError, graph_key

# Two layers with several heads: the attention, feed-forward and norm paths are all in the exported graph.
CONFIG = SLTConfig(token_dim=32, tiles_per_axis=4, width=48, heads=4, ff_dim=64, layers=2)
EXAMPLE = (torch.zeros(1, CONFIG.n_tokens, CONFIG.token_dim), torch.zeros(1, CONFIG.n_tokens, dtype=torch.bool))


def trained_looking_slt(seed: int = 0) -> SLT:
    """A random SLT whose layer norms and mask token are not at their initial values (so none is a no-op)."""
    torch.manual_seed(seed)
    slt = SLT(CONFIG).eval()
    with torch.no_grad():
        for name, parameter in slt.named_parameters():
            if "norm" in name or name == "mask_token":
                parameter.add_(0.3 * torch.randn_like(parameter))
    return slt


def inputs(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    tokens = 3.0 * torch.randn(batch, CONFIG.n_tokens, CONFIG.token_dim, generator=generator)
    mask = torch.rand(batch, CONFIG.n_tokens, generator=generator) < 0.5
    return tokens, mask


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    slt = trained_looking_slt()
    return slt, OnnxSLT(slt, threads=2, cache_dir=tmp_path_factory.mktemp("onnx"))


@pytest.mark.parametrize("batch", [1, 3])
def test_outputs_match_the_torch_model(exported, batch):
    slt, fast = exported
    tokens, mask = inputs(batch, seed=batch)
    with torch.no_grad():
        expected = slt(tokens, mask)
    got = fast(tokens, mask)
    assert got.shape == expected.shape == (batch, CONFIG.n_tokens, CONFIG.token_dim) and got.dtype == torch.float32
    assert torch.allclose(got, expected, atol=1e-4, rtol=1e-4), (got - expected).abs().max()


def test_masked_content_does_not_reach_the_output(exported):
    _, fast = exported
    tokens, mask = inputs(1, seed=5)
    changed = torch.where(mask[..., None], tokens + 10.0, tokens)  # only the masked tokens differ
    assert torch.equal(fast(tokens, mask), fast(changed, mask))


def test_same_input_same_output_bit_for_bit_across_calls_and_sessions(exported, tmp_path):
    slt, fast = exported
    tokens, mask = inputs(2, seed=7)
    first = fast(tokens, mask)
    assert torch.equal(first, fast(tokens, mask))
    reloaded = OnnxSLT(slt, threads=2, cache_dir=fast.session.path.parent)  # a new session on the cached graph
    assert reloaded.session.path == fast.session.path and torch.equal(first, reloaded(tokens, mask))


def test_export_is_cached_by_weights_and_written_atomically(tmp_path, monkeypatch):
    slt = trained_looking_slt(seed=1)
    first = OnnxSLT(slt, threads=1, cache_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.session.path.name]  # no temporary file left behind

    def no_export(*args, **kwargs):
        raise AssertionError("exported again although the graph is cached")

    monkeypatch.setattr(onnx_module, "export_graph", no_export)
    assert OnnxSLT(slt, threads=1, cache_dir=tmp_path).session.path == first.session.path
    with torch.no_grad():
        slt.up.bias.add_(1.0)
    assert graph_key(folded_for_inference(slt), EXAMPLE) not in first.session.path.name  # changed weights: another graph
    with pytest.raises(AssertionError, match="exported again"):
        OnnxSLT(slt, threads=1, cache_dir=tmp_path)


def test_failed_export_leaves_nothing(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(torch.onnx, "export", broken)
    with pytest.raises(RuntimeUnavailableError, match=r"to ONNX failed \(RuntimeError: exporter broke"):
        OnnxSLT(trained_looking_slt(), cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_damaged_cached_graph_is_exported_again(tmp_path):
    slt = trained_looking_slt(seed=2)
    path = OnnxSLT(slt, threads=1, cache_dir=tmp_path).session.path
    path.write_bytes(path.read_bytes()[:1000])  # truncated
    tokens, mask = inputs(1, seed=3)
    with torch.no_grad():
        expected = slt(tokens, mask)
    again = OnnxSLT(slt, threads=1, cache_dir=tmp_path)
    assert again.session.path == path and path.stat().st_size > 1000
    assert torch.allclose(again(tokens, mask), expected, atol=1e-4, rtol=1e-4)


def test_export_keeps_the_training_mode(tmp_path):
    slt = trained_looking_slt().train()
    OnnxSLT(slt, cache_dir=tmp_path)
    assert slt.training


def test_missing_runtime_says_what_to_install(tmp_path, monkeypatch):
    for missing in ("onnxruntime", "onnxscript"):  # onnxscript: only the export needs it
        with monkeypatch.context() as patch:
            patch.setitem(sys.modules, missing, None)  # import now raises ImportError
            with pytest.raises(RuntimeUnavailableError, match=missing + r".*pip install -e \"\.\[onnx\]\""):
                OnnxSLT(trained_looking_slt(), cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_cached_graph_needs_no_exporter(tmp_path, monkeypatch):
    slt = trained_looking_slt(seed=4)
    OnnxSLT(slt, threads=1, cache_dir=tmp_path)
    monkeypatch.setitem(sys.modules, "onnxscript", None)  # seconds to import; a cached graph does without it
    monkeypatch.setitem(sys.modules, "onnx", None)
    tokens, mask = inputs(1, seed=9)
    with torch.no_grad():
        assert torch.allclose(OnnxSLT(slt, threads=1, cache_dir=tmp_path)(tokens, mask), slt(tokens, mask), atol=1e-4)


def test_wrong_input_shape_is_refused_before_the_session(exported):
    _, fast = exported
    tokens, mask = inputs(1, seed=0)
    with pytest.raises(MaskError, match="tokens must have shape"):
        fast(tokens[:, :10], mask[:, :10])


def test_completer_on_the_onnx_runtime_completes_like_torch(tmp_path, monkeypatch):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path))
    completer = small_completer()
    fast = completer.with_runtime("onnx")
    assert fast.runtime == "onnx" and fast.slt is completer.slt and fast.pvae is completer.pvae
    assert isinstance(fast.slt_forward, OnnxSLT)
    sdf, mask = sphere_grid(32, 0.6), task_mask("half", 4)
    expected, got = completer.complete_grid(sdf, mask), fast.complete_grid(sdf, mask)
    assert np.abs(got - expected).max() < 1e-4
    assert np.array_equal(got, fast.complete_grid(sdf, mask))
    graphs = sorted(path.name.rsplit("-", 1)[0] for path in (tmp_path / "onnx").iterdir())
    assert graphs == ["slt"]  # exported to $POCLAB_CACHE/onnx
    with pytest.raises(ConfigError, match="unknown runtime 'tensorrt'"):
        Completer(completer.pvae, completer.slt, completer.config, runtime="tensorrt")


def test_cli_offers_the_same_runtimes():
    assert CLI_RUNTIMES == RUNTIMES == ("torch", "onnx", "onnx-int8")


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    slt = trained_looking_slt(seed=6)
    return slt, OnnxSLT(slt, threads=2, cache_dir=tmp_path_factory.mktemp("onnx-int8"), int8=True)


def test_int8_graph_quantizes_the_weight_products_of_the_layers_only(quantized):
    onnx = pytest.importorskip("onnx")  # installed with the onnx extra, like onnxruntime itself
    _, fast = quantized
    float_graph = onnx.load(str(fast.session.path.with_name(fast.session.path.name.replace("slt-int8-", "slt-"))))
    weights = {initializer.name for initializer in float_graph.graph.initializer}
    products = [node for node in float_graph.graph.node if node.op_type == "MatMul"]
    of_weights = [node.name for node in products if any(name in weights for name in node.input)]
    # the folded token embedding, in_proj, linear1 and linear2 of each layer, the linear up
    assert len(of_weights) == 2 + 3 * CONFIG.layers
    gemms = sum(node.op_type == "Gemm" for node in float_graph.graph.node)  # out_proj of each layer
    assert gemms == CONFIG.layers
    graph = onnx.load(str(fast.session.path))
    integer = [node for node in graph.graph.node if node.op_type in ("MatMulInteger", "DynamicQuantizeMatMul")]
    assert len(integer) == len(of_weights) - 2 + gemms  # those of the layers: not the embedding and the linear up
    left_float = {node.name for node in graph.graph.node if node.op_type == "MatMul"}
    assert {of_weights[0], of_weights[-1]} <= left_float
    assert left_float.isdisjoint(of_weights[1:-1])
    assert len(left_float) == len(products) - len(of_weights) + 2  # with the products of two activations


@pytest.mark.parametrize("batch", [1, 3])
def test_int8_outputs_are_close_to_the_torch_model_but_not_the_same(quantized, batch):
    slt, fast = quantized
    tokens, mask = inputs(batch, seed=10 + batch)
    with torch.no_grad():
        expected = slt(tokens, mask)
    got = fast(tokens, mask)
    assert got.shape == expected.shape and got.dtype == torch.float32
    error = (got - expected).abs().mean() / expected.abs().mean()
    assert 1e-5 < error < 0.03, error  # quantized (not float32 rounding), and within a few percent
    assert torch.equal(got, fast(tokens, mask))  # the same bit for bit from call to call


def test_int8_graph_is_cached_and_remade_from_the_float_graph_when_damaged(tmp_path, monkeypatch):
    slt = trained_looking_slt(seed=8)
    path = OnnxSLT(slt, threads=1, cache_dir=tmp_path, int8=True).session.path
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted([path.name, path.name.replace("slt-int8-", "slt-")])  # no temporary file left behind

    def no_export(*args, **kwargs):
        raise AssertionError("exported again although the float32 graph is cached")

    monkeypatch.setattr(onnx_module, "export_graph", no_export)
    monkeypatch.setitem(sys.modules, "onnxscript", None)
    tokens, mask = inputs(1, seed=4)
    first = OnnxSLT(slt, threads=1, cache_dir=tmp_path, int8=True)(tokens, mask)
    path.write_bytes(path.read_bytes()[:1000])  # truncated: quantized again, from the cached float32 graph
    again = OnnxSLT(slt, threads=1, cache_dir=tmp_path, int8=True)
    assert again.session.path == path and torch.equal(again(tokens, mask), first)


def test_completer_on_the_int8_runtime(tmp_path, monkeypatch):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path))
    completer = small_completer()
    fast = completer.with_runtime("onnx-int8")
    assert fast.runtime == "onnx-int8" and isinstance(fast.slt_forward, OnnxSLT) and fast.slt_forward.int8
    sdf, mask = sphere_grid(32, 0.6), task_mask("half", 4)
    expected, got = completer.complete_grid(sdf, mask), fast.complete_grid(sdf, mask)
    unknown = np.abs(got - expected)
    assert 0 < unknown.max() < 0.05 * np.abs(expected).max()
    assert np.array_equal(got, fast.complete_grid(sdf, mask))


def test_graph_key_depends_on_the_configuration():
    slt = trained_looking_slt()
    other = SLT(replace(CONFIG, dropout=0.0 if CONFIG.dropout else 0.1))
    other.load_state_dict(slt.state_dict())
    assert graph_key(slt, EXAMPLE) == graph_key(trained_looking_slt(), EXAMPLE)
    assert graph_key(slt, EXAMPLE) != graph_key(other, EXAMPLE)
    assert graph_key(slt, EXAMPLE) != graph_key(slt, (torch.zeros(2, *EXAMPLE[0].shape[1:]), EXAMPLE[1]))


def test_failed_quantization_is_one_line_and_leaves_only_the_float_graph(tmp_path, monkeypatch):
    quantization = pytest.importorskip("onnxruntime.quantization")

    def broken(*args, **kwargs):
        raise ValueError("quantizer broke\nsecond line")

    monkeypatch.setattr(quantization, "quantize_dynamic", broken)
    with pytest.raises(RuntimeUnavailableError, match=r"^quantizing the ONNX graph failed \(ValueError: quantizer "
                                                      r"broke\); use the onnx or torch runtime$"):
        OnnxSLT(trained_looking_slt(seed=9), threads=1, cache_dir=tmp_path, int8=True)
    names = [path.name for path in tmp_path.iterdir()]  # the float32 graph only: no 8-bit one, no scratch file
    assert len(names) == 1 and names[0].startswith("slt-") and "int8" not in names[0], names
