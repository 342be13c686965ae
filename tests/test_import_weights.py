"""`poclab import-weights`: checkpoints laid out like the authors' code map into poclab models that compute the same.

The files here are synthetic: random tensors under the names and shapes of the authors' LightningModules, for a
small configuration (token size 24, a multiple of 6, so that the positional encodings match channel for channel)
and, for names and shapes only, for the paper preset on the meta device. The references are written out with
functional torch ops from the same tensors, independently of poclab's modules.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F

from poclab.cli import main
from poclab.errors import CheckpointError
from poclab.models.config import ModelConfig, PVAEConfig, SLTConfig
from poclab.models.import_weights import (
    PVAE_GAPS, authors_config, check_layout, import_weights, map_pvae, map_slt, pvae_layout, slt_layout,
)


def authors_small_config() -> ModelConfig:
    """8^3 tiles, three encoder stages of 4 ConvBlocks (as theirs), latents of 3 x 2^3 = 24 numbers, 4^3 tokens."""
    vae = PVAEConfig(tile_size=8, encoder_channels=(4, 8, 16), latent_channels=3, decoder_channels=(8, 4),
                     blocks_per_stage=4)
    slt = SLTConfig(token_dim=vae.token_dim, tiles_per_axis=4, width=16, heads=2, ff_dim=24, layers=2, dropout=0.0)
    return ModelConfig(name="paper", resolution=32, tile_size=8, vae=vae, slt=slt)


def random_state(layout: dict, seed: int = 0, device: str = "cpu") -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in layout.items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7)
        elif device == "meta":
            state[key] = torch.empty(shape, device="meta")
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=generator) + 0.5
        else:
            state[key] = torch.randn(shape, generator=generator) * 0.3
    return state


def write_lightning(path, state, hyper=None):
    torch.save({"epoch": 3, "global_step": 1234, "pytorch-lightning_version": "2.5.0.post0", "state_dict": state,
                "hyper_parameters": hyper or {}}, path)
    return path


# --- references, written from the authors' forward pass with functional ops -----------------------------------------

def their_positions(tiles: int, channels: int) -> torch.Tensor:
    """Their 3D encoding of a tiles^3 grid, flattened (D, H, W) row-major: per axis c = 2 ceil(channels / 6)
    channels, sin and cos of each frequency 10000^(-2m/c) side by side, the three axes concatenated and cut."""
    c = 2 * math.ceil(channels / 6)
    rows = []
    for x, y, z in itertools.product(range(tiles), repeat=3):
        row = []
        for p in (x, y, z):
            for m in range(c // 2):
                angle = p * 10000.0 ** (-2 * m / c)
                row += [math.sin(angle), math.cos(angle)]
        rows.append(row[:channels])
    return torch.tensor(rows, dtype=torch.float32)


def layer_norm(x, s, p):
    return F.layer_norm(x, x.shape[-1:], s[f"{p}.weight"], s[f"{p}.bias"], 1e-5)


def their_slt(s: dict, tokens: torch.Tensor, mask: torch.Tensor, heads: int, layers: int) -> torch.Tensor:
    b, t, d = tokens.shape
    x = tokens.clone()
    x[mask] = s["constant_learnable_mask_tensors"].reshape(-1)
    x = x @ s["redundant_mapping.weight"].T + s["redundant_mapping.bias"]
    x = torch.cat([their_positions(round(t ** (1 / 3)), d).expand(b, t, d), x], dim=2)
    h = x @ s["mapping_down.weight"].T + s["mapping_down.bias"]
    w = h.shape[-1]
    for i in range(layers):
        p = f"regular_transformer.layers.{i}"
        q, k, v = (h @ s[f"{p}.self_attn.in_proj_weight"].T + s[f"{p}.self_attn.in_proj_bias"]).split(w, dim=-1)
        q, k, v = (z.reshape(b, t, heads, w // heads).transpose(1, 2) for z in (q, k, v))
        attention = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(w // heads), dim=-1) @ v
        attention = attention.transpose(1, 2).reshape(b, t, w)
        attention = attention @ s[f"{p}.self_attn.out_proj.weight"].T + s[f"{p}.self_attn.out_proj.bias"]
        h = layer_norm(h + attention, s, f"{p}.norm1")  # post-LayerNorm, as torch's default layer
        ff = torch.relu(h @ s[f"{p}.linear1.weight"].T + s[f"{p}.linear1.bias"])
        h = layer_norm(h + ff @ s[f"{p}.linear2.weight"].T + s[f"{p}.linear2.bias"], s, f"{p}.norm2")
    h = layer_norm(h, s, "regular_transformer.norm")
    return h @ s["mapping_up.weight"].T + s["mapping_up.bias"]


def their_conv_bn_relu(s, name, x):
    y = F.conv3d(x, s[f"{name}.conv.0.weight"], s[f"{name}.conv.0.bias"], padding=1)
    y = F.batch_norm(y, s[f"{name}.conv.1.running_mean"], s[f"{name}.conv.1.running_var"],
                     s[f"{name}.conv.1.weight"], s[f"{name}.conv.1.bias"], training=False, eps=1e-5)
    return torch.relu(y)


# --- SLT ----------------------------------------------------------------------------------------------------------

def test_an_imported_slt_computes_what_the_authors_forward_pass_computes(tmp_path):
    from poclab.models.checkpoint import load_checkpoint

    config = authors_small_config()
    state = random_state(slt_layout(config))
    state["fdecoder.conv7.weight"] = torch.zeros(1)  # their frozen P-VAE copy: ignored
    source = write_lightning(tmp_path / "slt.ckpt", state, {"layers": 2, "dim_size": 16, "heads": 2,
                                                            "latent_dim": 3, "resolution": 32,
                                                            "target_resolution": 8})
    out = import_weights(source, "slt", tmp_path / "slt.pt", config=config)
    ckpt = load_checkpoint(out, "slt", expect_preset="paper")
    assert ckpt.config.slt.norm_first is False and ckpt.step == 1234
    assert ckpt.extra["imported_from"] == "authors" and len(ckpt.extra["source_sha256"]) == 64
    assert "pvae_sha256" not in ckpt.extra  # the completer then checks no P-VAE hash
    generator = torch.Generator().manual_seed(1)
    tokens = torch.randn(2, 64, 24, generator=generator)
    mask = torch.rand(2, 64, generator=generator) < 0.5
    with torch.no_grad():
        ours = ckpt.model(tokens, mask)
    expected = their_slt(state, tokens, mask, heads=2, layers=2)
    torch.testing.assert_close(ours, expected, atol=2e-5, rtol=1e-4)


def test_the_paper_layout_maps_onto_the_paper_slt_shape_for_shape():
    from poclab.models.slt import SLT

    config = authors_config()
    mapped = map_slt(random_state(slt_layout(config), device="meta"), config)
    with torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in SLT(config.slt).state_dict().items()}
    assert {k: tuple(v.shape) for k, v in mapped.items()} == expected
    assert sum(math.prod(s) for s in slt_layout(config).values()) == sum(math.prod(s) for s in expected.values())


def test_the_paper_positional_columns_fold_to_within_float_rounding():
    """4096 channels are no multiple of 6: one low-frequency channel of theirs has no counterpart and goes into the
    bias; the first linear map still gives their output."""
    from poclab.models.import_weights.mapping import _map_down
    from poclab.models.slt import TokenEmbedding

    config = authors_config()
    d, w = config.slt.token_dim, 64  # a narrow width keeps the test light; the columns are what is tested
    config = ModelConfig(name="paper", resolution=128, tile_size=32, vae=config.vae,
                         slt=SLTConfig(token_dim=d, width=w, heads=4, ff_dim=w, layers=1, norm_first=False))
    generator = torch.Generator().manual_seed(2)
    weight, bias = torch.randn(w, 2 * d, generator=generator) * 0.05, torch.randn(w, generator=generator)
    embed = TokenEmbedding(config.slt)
    embed.token.weight.data = torch.eye(d)
    embed.token.bias.data.zero_()
    embed.down.weight.data, embed.down.bias.data = _map_down(weight, bias, config)
    tokens = torch.randn(1, 64, d, generator=generator)
    with torch.no_grad():
        ours = embed(tokens)
    expected = torch.cat([their_positions(4, d)[None], tokens], dim=2) @ weight.T + bias
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=1e-5)


def test_vae_records_the_pvae_hash(tmp_path):
    from poclab.models.checkpoint import file_sha256, load_checkpoint, save_checkpoint
    from poclab.models.pvae import PVAE

    config = authors_small_config()
    vae = save_checkpoint(tmp_path / "pvae.pt", PVAE(config.vae), config, "pvae")
    source = write_lightning(tmp_path / "slt.ckpt", random_state(slt_layout(config)))
    out = import_weights(source, "slt", tmp_path / "slt.pt", vae=vae, config=config)
    assert load_checkpoint(out, "slt").extra["pvae_sha256"] == file_sha256(vae)


# --- P-VAE --------------------------------------------------------------------------------------------------------

def test_the_pvae_tensors_with_a_counterpart_compute_their_layers():
    """Their first and last layers (and every encoder stage) computed by poclab's modules with the mapped tensors."""
    from poclab.models.pvae import PVAE

    config = authors_small_config()
    state = random_state(pvae_layout(config.vae), seed=3)
    model = PVAE(config.vae).eval()
    result = model.load_state_dict(map_pvae(state, config.vae), strict=False)
    assert not result.unexpected_keys
    assert sorted(result.missing_keys) == [f"decoder.layers.{i}.transposed.{p}" for i in (0, 1)
                                           for p in ("bias", "weight")]
    generator = torch.Generator().manual_seed(4)
    enc, dec = model.encoder.layers, model.decoder.layers
    with torch.no_grad():
        x = torch.randn(2, 1, 8, 8, 8, generator=generator)
        y = x
        for name in ("convblock1", "convblock1_1", "convblock2", "convblock2_1"):
            y = their_conv_bn_relu(state, f"encoder.{name}", y)
        torch.testing.assert_close(enc[0](x), y + x, atol=1e-5, rtol=1e-5)  # stage 1, SDF broadcast onto channels
        x = torch.randn(2, 4, 4, 4, 4, generator=generator)
        torch.testing.assert_close(enc[1].conv(x), F.conv3d(x, state["encoder.sk2.weight"], state["encoder.sk2.bias"],
                                                            stride=2, padding=1), atol=1e-5, rtol=1e-5)
        y = x
        for name in ("convblock3", "convblock3_1", "convblock4", "convblock4_1"):
            y = their_conv_bn_relu(state, f"encoder.{name}", y)
        skip = F.conv3d(x, state["encoder.conv_map4.weight"], state["encoder.conv_map4.bias"])
        torch.testing.assert_close(enc[2](x), y + skip, atol=1e-5, rtol=1e-5)
        h = torch.randn(2, 16, 2, 2, 2, generator=generator)
        torch.testing.assert_close(enc[-1](h), F.conv3d(h, state["encoder.conv7.weight"], state["encoder.conv7.bias"]),
                                   atol=1e-5, rtol=1e-5)
        z = torch.randn(2, 3, 2, 2, 2, generator=generator)  # decoder layer 1: conv5 + batchnorm3d5
        y = F.conv3d(z, state["decoder.conv5.weight"], state["decoder.conv5.bias"], padding=1)
        y = F.batch_norm(y, state["decoder.batchnorm3d5.running_mean"], state["decoder.batchnorm3d5.running_var"],
                         state["decoder.batchnorm3d5.weight"], state["decoder.batchnorm3d5.bias"], eps=1e-5)
        torch.testing.assert_close(dec[0].norm(dec[0].conv(z)), y, atol=1e-5, rtol=1e-5)
        u = torch.randn(2, 8, 4, 4, 4, generator=generator)  # the last layer, conv4, has no BatchNorm in theirs
        torch.testing.assert_close(dec[1].norm(dec[1].conv(u)), F.conv3d(u, state["decoder.conv4.weight"],
                                                                        state["decoder.conv4.bias"], padding=1),
                                   atol=1e-5, rtol=1e-5)
        v = torch.randn(2, 4, 8, 8, 8, generator=generator)
        torch.testing.assert_close(dec[2](v), F.conv3d(v, state["decoder.linear_down.weight"],
                                                       state["decoder.linear_down.bias"]), atol=1e-5, rtol=1e-5)


def test_the_paper_pvae_layout_has_their_names_and_parameter_count():
    layout = pvae_layout(ModelConfig.preset("paper").vae)
    assert layout["encoder.convblock10_1.conv.0.weight"] == (512, 512, 3, 3, 3)
    assert layout["encoder.conv11.weight"] == (1024, 512, 1, 1, 1)
    assert layout["decoder.sk6.weight"] == (256, 256, 3, 3, 3) and "decoder.batchNorm3d4.weight" not in layout
    params = sum(math.prod(s) for k, s in layout.items() if not k.endswith(("running_mean", "running_var", "tracked")))
    assert 60e6 < params < 66e6  # the paper's 62.6M P-VAE


def test_a_pvae_that_fits_their_layout_is_refused_in_one_line(tmp_path):
    config = authors_small_config()
    source = write_lightning(tmp_path / "pvae.ckpt", random_state(pvae_layout(config.vae)))
    with pytest.raises(CheckpointError, match="computes another function") as info:
        import_weights(source, "pvae", tmp_path / "pvae.pt", config=config)
    assert "\n" not in str(info.value) and all(gap in str(info.value) for gap in PVAE_GAPS)
    assert not (tmp_path / "pvae.pt").exists()


# --- errors -------------------------------------------------------------------------------------------------------

def run_cli(capsys, *argv) -> tuple[int, str]:
    status = main(["import-weights", *map(str, argv)])
    err = capsys.readouterr().err.strip()
    return status, err


def test_the_command_writes_an_slt_of_the_paper_preset(tmp_path, capsys, monkeypatch):
    import poclab.models.import_weights.mapping as module

    config = authors_small_config()
    monkeypatch.setattr(module.ModelConfig, "preset", staticmethod(lambda name: config))
    source = write_lightning(tmp_path / "slt.ckpt", {f"module.{k}": v for k, v in
                                                     random_state(slt_layout(config)).items()})  # DDP prefixes
    status = main(["import-weights", str(source), "--kind", "slt", "-o", str(tmp_path / "slt.pt")])
    assert status == 0 and "slt of preset 'paper'" in capsys.readouterr().out


@pytest.mark.parametrize("damage, message", [
    (lambda s: s.pop("mapping_up.bias"), "no tensor for 'mapping_up.bias'"),
    (lambda s: s.update({"mapping_down.weight": torch.zeros(16, 40)}),
     "key 'mapping_down.weight' has shape [16, 40] where the paper preset expects [16, 48]"),
    (lambda s: s.update({"extra_head.weight": torch.zeros(3)}), "key 'extra_head.weight' is no part of"),
    (lambda s: s.update({"encoder.conv7.weight": torch.zeros(3)}), "pass --kind pvae"),
])
def test_a_file_that_does_not_fit_gets_one_line_naming_the_key(tmp_path, capsys, monkeypatch, damage, message):
    import poclab.models.import_weights.mapping as module

    config = authors_small_config()
    monkeypatch.setattr(module.ModelConfig, "preset", staticmethod(lambda name: config))
    state = random_state(slt_layout(config))
    if "conv7" in message or "kind pvae" in message:
        state = {"encoder.conv7.weight": torch.zeros(6, 16, 1, 1, 1), **state}
    else:
        damage(state)
    source = write_lightning(tmp_path / "slt.ckpt", state)
    status, err = run_cli(capsys, source, "--kind", "slt", "-o", tmp_path / "slt.pt")
    assert status == 2 and len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "slt.pt").exists()


def test_other_settings_of_their_run_are_named(tmp_path):
    config = authors_small_config()
    source = write_lightning(tmp_path / "slt.ckpt", random_state(slt_layout(config)), {"layers": 12})
    with pytest.raises(CheckpointError, match="trained with layers=12 where the paper preset has 2"):
        import_weights(source, "slt", tmp_path / "slt.pt", config=config)


def test_a_file_that_is_no_torch_file_gets_one_line(tmp_path, capsys):
    source = tmp_path / "weights.ckpt"
    source.write_text("not a checkpoint\n")
    status, err = run_cli(capsys, source, "--kind", "slt", "-o", tmp_path / "slt.pt")
    assert status == 2 and len(err.splitlines()) == 1 and "not a torch file" in err, err


def test_a_file_that_pickles_code_is_refused_unopened(tmp_path, capsys):
    source = tmp_path / "weights.ckpt"
    torch.save({"state_dict": {}, "callback": CheckpointError("x")}, source)
    status, err = run_cli(capsys, source, "--kind", "slt", "-o", tmp_path / "slt.pt")
    assert status == 2 and len(err.splitlines()) == 1 and "refused" in err, err


def test_check_layout_reports_the_first_key_in_file_order():
    config = authors_small_config()
    state = random_state(slt_layout(config))
    state["redundant_mapping.bias"] = torch.zeros(5)
    state["mapping_up.bias"] = torch.zeros(5)
    with pytest.raises(CheckpointError, match="redundant_mapping.bias"):
        check_layout(state, "slt", authors_config(config))
