"""SLT: shapes, no leak through the mask, the loss against a manual loop, configs, depth growth, the AR baseline."""

from dataclasses import replace

import pytest
import torch

from poclab.errors import ConfigError, MaskError, PoclabError
from poclab.geometry.tiles import tile_coords
from poclab.models.autoregressive import AutoregressiveTransformer
from poclab.models.config import ModelConfig, SLTConfig
from poclab.models.positional import sinusoidal_encoding_3d
from poclab.complete.onnx_runtime import FoldedTokenEmbedding, folded_for_inference
from poclab.models.slt import SLT, slt_loss
from poclab.train.depth_growth import grow_depth

SMALL = SLTConfig(token_dim=24, width=32, heads=4, ff_dim=64, layers=2, dropout=0.0)


def n_params(module):
    return sum(p.numel() for p in module.parameters())


def inputs(config, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(batch, config.n_tokens, config.token_dim, generator=g)
    mask = torch.rand(batch, config.n_tokens, generator=g) < 0.5
    return tokens, mask


def test_tiny_shapes_and_parameter_counts():
    config = ModelConfig.preset("tiny").slt
    torch.manual_seed(0)
    model = SLT(config)
    tokens, mask = inputs(config)
    assert model(tokens, mask).shape == tokens.shape
    with torch.device("meta"):  # the paper model's 0.5 B parameters, counted without allocating them
        paper = SLT(ModelConfig.preset("paper").slt)
    d, w = 4096, 2048
    per_layer = 4 * w * w + 4 * w + 2 * w * 2048 + 2048 + w + 4 * w  # attention, feed-forward, two LayerNorms
    expected = d + (d * d + d) + (2 * d * w + w) + 20 * per_layer + 2 * w + (w * d + d)
    assert n_params(paper) == expected
    print(f"SLT parameters: tiny {n_params(model):,}, paper {n_params(paper):,}")


def test_masked_content_cannot_leak():
    torch.manual_seed(0)
    model = SLT(SMALL).eval()
    tokens, mask = inputs(SMALL)
    changed = torch.where(mask[..., None], torch.randn_like(tokens) * 100, tokens)
    with torch.no_grad():
        torch.testing.assert_close(model(tokens, mask), model(changed, mask), rtol=0, atol=0)
        # ...while the given tokens do matter, everywhere
        other = torch.where(mask[..., None], tokens, tokens + 1.0)
        assert (model(tokens, mask) - model(other, mask)).abs().amax(dim=-1).min() > 0
        # with everything masked the output is input-independent
        full = torch.ones_like(mask)
        torch.testing.assert_close(model(tokens, full), model(torch.zeros_like(tokens), full), rtol=0, atol=0)


def test_positions_matter_and_mask_token_learns():
    torch.manual_seed(0)
    model = SLT(SMALL)
    torch.testing.assert_close(model.embed.position, sinusoidal_encoding_3d(tile_coords(4), SMALL.token_dim))
    tokens = torch.zeros(1, 64, SMALL.token_dim)
    out = model.eval()(tokens, torch.ones(1, 64, dtype=torch.bool))
    assert (out[0, 0] - out[0, 63]).abs().max() > 1e-4  # same input token, different tiles, different output
    model.train()
    pred = model(*inputs(SMALL))
    pred.sum().backward()
    assert model.mask_token.grad.abs().sum() > 0


def test_bad_inputs():
    model = SLT(SMALL)
    tokens, mask = inputs(SMALL)
    with pytest.raises(MaskError, match="bool"):
        model(tokens, mask.float())
    with pytest.raises(MaskError, match=r"\[B, 64, 24\]"):
        model(tokens[:, :10], mask[:, :10])


def manual_loss(pred, target, mask):
    total = 0.0
    for p, t, m in zip(pred, target, mask):
        n, masked = len(m), int(m.sum())
        err = [float((p[i] - t[i]).abs().mean()) for i in range(n)]
        l_m = sum(e for e, x in zip(err, m) if x) / masked if masked else 0.0
        l_n = sum(e for e, x in zip(err, m) if not x) / (n - masked) if masked < n else 0.0
        total += masked / n * l_m + (n - masked) / n * l_n
    return total / len(pred)


def test_slt_loss_against_manual():
    g = torch.Generator().manual_seed(4)
    pred, target = torch.randn(4, 64, 24, generator=g), torch.randn(4, 64, 24, generator=g)
    mask = torch.rand(4, 64, generator=g) < 0.3
    mask[1] = True  # all masked
    mask[2] = False  # none masked
    loss, logs = slt_loss(pred, target, mask)
    assert loss.item() == pytest.approx(manual_loss(pred, target, mask), rel=1e-5)
    # alpha = M/N, beta = (N-M)/N make every tile weigh the same: the plain mean L1
    assert loss.item() == pytest.approx((pred - target).abs().mean().item(), rel=1e-5)
    assert logs["loss"] == pytest.approx(loss.item())
    only_known = slt_loss(pred[2:3], target[2:3], mask[2:3])[1]
    assert only_known["l1_masked"] == 0.0 and only_known["l1_known"] > 0


def test_determinism_under_seed():
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        outs.append(SLT(SMALL).eval()(*inputs(SMALL)))
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


def test_model_config_presets():
    tiny, paper = ModelConfig.preset("tiny"), ModelConfig.preset("paper")
    assert (paper.resolution, paper.tile_size, paper.vae.token_dim, paper.slt.width) == (128, 32, 4096, 2048)
    assert (paper.slt.heads, paper.slt.ff_dim, paper.slt.layers) == (16, 2048, 20)
    assert (tiny.resolution, tiny.tile_size, tiny.n_tokens, tiny.tile_side, paper.tile_side) == (64, 16, 64, 0.5, 0.5)
    for config in (tiny, paper):
        assert ModelConfig.from_dict(config.to_dict()) == config
    # the training settings of the paper (appendix E), kept by the trainers, not in the architecture
    from poclab.train.train_slt import SLTTrainConfig, _resolved as slt_resolved
    from poclab.train.train_vae import VAETrainConfig, _resolved as vae_resolved

    slt = slt_resolved(SLTTrainConfig(), paper)
    assert (slt.lr, slt.weight_decay, slt.warmup, slt.steps, slt.batch, slt.betas) == (
        1e-5, 0.05, 1400, 120_000, 64, (0.9, 0.99))
    vae = vae_resolved(VAETrainConfig(), paper)
    assert (vae.lr, vae.batch, vae.kl_weight) == (1e-4, 128, 1e-6)
    assert slt_resolved(SLTTrainConfig(), tiny).lr == 3e-4 and vae_resolved(VAETrainConfig(), tiny).batch == 64
    with pytest.raises(ConfigError, match="tiny, paper") as info:
        ModelConfig.preset("huge")
    assert isinstance(info.value, PoclabError)
    with pytest.raises(ConfigError, match="token_dim"):
        ModelConfig(name="x", resolution=64, tile_size=16, vae=tiny.vae, slt=SMALL)
    with pytest.raises(ConfigError, match="unknown fields"):
        ModelConfig.from_dict({**tiny.to_dict(), "slt": {"width": 3}})


def test_configs_saved_with_training_settings_still_load():
    # earlier versions saved learning rates, batches and steps beside the architecture
    saved = ModelConfig.preset("tiny").to_dict()
    saved["vae"] |= dict(kl_weight=0.0, lr=1e-4, batch_size=64)
    saved["slt"] |= dict(random_mask_ratio=0.4, lr=3e-4, betas=[0.9, 0.99], weight_decay=0.05, warmup_steps=200,
                         steps=8000, batch_size=64, retrieval_hint=False)
    assert ModelConfig.from_dict(saved) == ModelConfig.preset("tiny")
    saved["slt"]["width_typo"] = 3
    with pytest.raises(ConfigError, match="unknown fields"):
        ModelConfig.from_dict(saved)


def test_autoregressive_is_causal_and_generates():
    torch.manual_seed(0)
    model = AutoregressiveTransformer(SMALL).eval()
    tokens, _ = inputs(SMALL, batch=1)
    changed = tokens.clone()
    changed[:, 10] += 5.0
    with torch.no_grad():
        a, b = model(tokens), model(changed)
    torch.testing.assert_close(a[:, :11], b[:, :11])  # outputs up to 10 read tokens 0..9 only
    assert (a[:, 11:] - b[:, 11:]).abs().amax(dim=-1).min() > 0
    generated = model.generate(8, batch_size=2)
    assert generated.shape == (2, 8, 24)
    with torch.no_grad():  # each generated token is the teacher-forced prediction from the ones before it
        torch.testing.assert_close(model(generated), generated, atol=1e-5, rtol=1e-5)
    assert model.generate().shape == (1, 64, 24)


def test_grow_depth_keeps_the_function_and_spreads_the_new_layers():
    torch.manual_seed(0)
    model = SLT(SMALL).eval()
    tokens, mask = inputs(SMALL)
    grown = grow_depth(model, 5)  # 2 -> 5: old, new, old, new, new
    assert len(grown.blocks.layers) == 5 and grown.config.layers == 5 and not grown.training
    with torch.no_grad():  # PyTorch's fused encoder-layer kernel
        torch.testing.assert_close(grown(tokens, mask), model(tokens, mask), rtol=0, atol=1e-6)
    torch.testing.assert_close(grown(tokens, mask), model(tokens, mask), rtol=0, atol=1e-6)  # the Python path
    same = grow_depth(model, 2)
    assert same is not model and all(torch.equal(v, model.state_dict()[k]) for k, v in same.state_dict().items())
    old = [model.blocks.layers[i].state_dict() for i in range(2)]
    for position, source in ((0, 0), (2, 1)):
        kept = grown.blocks.layers[position].state_dict()
        assert all(torch.equal(kept[k], old[source][k]) for k in kept)
    new = [grown.blocks.layers[i] for i in (1, 3, 4)]
    assert all(torch.count_nonzero(layer.linear2.weight) == 0 for layer in new)
    assert not torch.equal(new[0].linear1.weight, new[1].linear1.weight)  # each new layer has its own draw
    assert grow_depth(model.train(), 3).training  # the copy keeps the mode, dropout included
    # and it trains: the zeroed maps get gradients
    loss, _ = slt_loss(grown.train()(tokens, mask), tokens, mask)
    loss.backward()
    assert all(layer.linear2.weight.grad.abs().sum() > 0 for layer in new)


def test_grow_depth_refuses_to_shrink_or_grow_post_norm_stacks():
    with pytest.raises(ConfigError, match="at least 2"):  # 1 layer < 2
        grow_depth(SLT(SMALL), 1)
    with pytest.raises(ConfigError, match="pre-LayerNorm"):
        grow_depth(SLT(replace(SMALL, norm_first=False)), 3)


def test_folded_embedding_is_the_same_function_with_one_product():
    torch.manual_seed(0)
    model = SLT(SMALL).train()
    with torch.no_grad():  # biases away from their initial values, so that each term of the fold is exercised
        for parameter in (model.embed.token.bias, model.embed.down.bias, model.mask_token):
            parameter.add_(torch.randn_like(parameter))
    folded = folded_for_inference(model)
    assert isinstance(folded.embed, FoldedTokenEmbedding) and not folded.training and model.training
    assert folded.embed.weight.shape == (SMALL.width, SMALL.token_dim)  # one D -> width product
    assert folded.embed.bias.shape == (SMALL.n_tokens, SMALL.width)  # a constant per tile position
    assert n_params(folded) == n_params(model) - n_params(model.embed)  # buffers: nothing left to train
    tokens, mask = inputs(SMALL, batch=3, seed=4)
    with torch.no_grad():
        expected = model.eval()(tokens, mask)
        torch.testing.assert_close(folded(tokens, mask), expected, rtol=1e-5, atol=1e-5)
        # the embedding alone, against its definition written out
        position = sinusoidal_encoding_3d(tile_coords(SMALL.tiles_per_axis), SMALL.token_dim)
        by_hand = model.embed.down(torch.cat([model.embed.token(tokens), position.expand(3, -1, -1)], dim=-1))
        torch.testing.assert_close(folded.embed(tokens), by_hand, rtol=1e-5, atol=1e-5)
