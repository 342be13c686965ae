"""The SLT run by ONNX Runtime against the PyTorch model: same outputs, stable from call to call, cached export."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from completion_helpers import small_completer, sphere_grid
from poclab.cli.complete_cmd import RUNTIMES as CLI_RUNTIMES
from poclab.models.config import SLTConfig
from poclab.models.masks import task_mask
from poclab.models.slt import SLT
from poclab.pipelines import onnx_slt as onnx_module
from poclab.pipelines.complete import Completer
from poclab.pipelines.onnx_slt import RUNTIMES, RuntimeUnavailableError, graph_key, onnx_slt

# Two layers with several heads: the attention, feed-forward and norm paths are all in the exported graph.
CONFIG = SLTConfig(token_dim=32, tiles_per_axis=4, width=48, heads=4, ff_dim=64, layers=2)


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
    return slt, onnx_slt(slt, threads=2, cache_dir=tmp_path_factory.mktemp("onnx"))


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
    reloaded = onnx_slt(slt, threads=2, cache_dir=fast.path.parent)  # a new session on the cached graph
    assert reloaded.path == fast.path and torch.equal(first, reloaded(tokens, mask))


def test_export_is_cached_by_weights_and_written_atomically(tmp_path, monkeypatch):
    slt = trained_looking_slt(seed=1)
    first = onnx_slt(slt, threads=1, cache_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.path.name]  # no temporary file left behind

    def no_export(*args, **kwargs):
        raise AssertionError("exported again although the graph is cached")

    monkeypatch.setattr(onnx_module, "export_slt", no_export)
    assert onnx_slt(slt, threads=1, cache_dir=tmp_path).path == first.path
    with torch.no_grad():
        slt.up.bias.add_(1.0)
    assert graph_key(slt) not in first.path.name  # changed weights name another graph
    with pytest.raises(AssertionError, match="exported again"):
        onnx_slt(slt, threads=1, cache_dir=tmp_path)


def test_failed_export_leaves_nothing(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(torch.onnx, "export", broken)
    with pytest.raises(RuntimeUnavailableError, match=r"to ONNX failed \(RuntimeError: exporter broke"):
        onnx_slt(trained_looking_slt(), cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_damaged_cached_graph_is_exported_again(tmp_path):
    slt = trained_looking_slt(seed=2)
    path = onnx_slt(slt, threads=1, cache_dir=tmp_path).path
    path.write_bytes(path.read_bytes()[:1000])  # truncated
    tokens, mask = inputs(1, seed=3)
    with torch.no_grad():
        expected = slt(tokens, mask)
    again = onnx_slt(slt, threads=1, cache_dir=tmp_path)
    assert again.path == path and path.stat().st_size > 1000
    assert torch.allclose(again(tokens, mask), expected, atol=1e-4, rtol=1e-4)


def test_export_keeps_the_training_mode(tmp_path):
    slt = trained_looking_slt().train()
    onnx_slt(slt, cache_dir=tmp_path)
    assert slt.training


def test_missing_runtime_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime now raises ImportError
    with pytest.raises(RuntimeUnavailableError, match=r"onnxruntime.*pip install -e \"\.\[onnx\]\""):
        onnx_slt(trained_looking_slt(), cache_dir=tmp_path)


def test_wrong_input_shape_is_refused_before_the_session(exported):
    _, fast = exported
    tokens, mask = inputs(1, seed=0)
    with pytest.raises(Exception, match="tokens must have shape"):
        fast(tokens[:, :10], mask[:, :10])


def test_completer_on_the_onnx_runtime_completes_like_torch(tmp_path, monkeypatch):
    monkeypatch.setenv("POCLAB_CACHE", str(tmp_path))
    completer = small_completer()
    fast = completer.with_runtime("onnx")
    assert fast.runtime == "onnx" and fast.slt is completer.slt and fast.pvae is completer.pvae
    sdf, mask = sphere_grid(32, 0.6), task_mask("half", 4)
    expected, got = completer.complete_grid(sdf, mask), fast.complete_grid(sdf, mask)
    assert np.abs(got - expected).max() < 1e-4
    assert np.array_equal(got, fast.complete_grid(sdf, mask))
    assert (tmp_path / "onnx").is_dir()  # the graph went to $POCLAB_CACHE/onnx
    with pytest.raises(RuntimeUnavailableError, match="unknown runtime 'tensorrt'"):
        Completer(completer.pvae, completer.slt, completer.config, runtime="tensorrt")


def test_cli_offers_the_same_runtimes():
    assert CLI_RUNTIMES == RUNTIMES == ("torch", "onnx")


def test_graph_key_depends_on_the_configuration():
    slt = trained_looking_slt()
    other = SLT(replace(CONFIG, dropout=0.0 if CONFIG.dropout else 0.1))
    other.load_state_dict(slt.state_dict())
    assert graph_key(slt) == graph_key(trained_looking_slt()) != graph_key(other)
