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
    authors_config, check_layout, import_weights, map_pvae, map_slt, pvae_layout, slt_layout,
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

    config = authors_config(authors_small_config())  # an SLT of theirs reads their P-VAE's latents
    vae = save_checkpoint(tmp_path / "pvae.pt", PVAE(config.vae), config, "pvae")
    source = write_lightning(tmp_path / "slt.ckpt", random_state(slt_layout(config)))
    out = import_weights(source, "slt", tmp_path / "slt.pt", vae=vae, config=config)
    assert load_checkpoint(out, "slt").extra["pvae_sha256"] == file_sha256(vae)


# --- P-VAE --------------------------------------------------------------------------------------------------------

def their_encoder(s: dict, x: torch.Tensor, stages: int) -> torch.Tensor:
    """Their encoder: per stage four conv-BN-ReLU blocks plus the stage input (broadcast for the SDF, else through
    conv_map), then a stride-2 conv plus a max-pool of kernel 3 and padding 1 of that sum; a final 1x1 conv."""
    h = x
    for stage in range(stages):
        a, b = 2 * stage + 1, 2 * stage + 2
        y = h
        for name in (f"convblock{a}", f"convblock{a}_1", f"convblock{b}", f"convblock{b}_1"):
            y = their_conv_bn_relu(s, f"encoder.{name}", y)
        skip = s.get(f"encoder.conv_map{b}.weight")
        h = y + (h if skip is None else F.conv3d(h, skip, s[f"encoder.conv_map{b}.bias"]))
        if stage < stages - 1:
            down = f"encoder.sk{b}"
            h = F.conv3d(h, s[f"{down}.weight"], s[f"{down}.bias"], stride=2, padding=1) + \
                F.max_pool3d(h, 3, stride=2, padding=1)
    return F.conv3d(h, s[f"encoder.conv{2 * stages + 1}.weight"], s[f"encoder.conv{2 * stages + 1}.bias"])


def their_rows(out: torch.Tensor) -> torch.Tensor:
    """Their posterior means, one row of C channels per latent position: [B, 2C, 2, 2, 2] -> [B * 8, C]."""
    b, c2 = out.shape[:2]
    return out.permute(0, 2, 3, 4, 1).reshape(b * 8, c2)[:, : c2 // 2]


def their_decoder(s: dict, rows: torch.Tensor, layers: list[tuple[int, str | None]]) -> torch.Tensor:
    """Their decoder on rows [B * 8, C] reshaped straight to [B, C, 2, 2, 2]: per layer conv (+ BN), then ReLU of
    the transposed conv plus the trilinear upsampling, both of that output; a final 1x1 conv."""
    c = rows.shape[1]
    h = rows.reshape(-1, c, 2, 2, 2)
    for n, norm in layers:
        y = F.conv3d(h, s[f"decoder.conv{n}.weight"], s[f"decoder.conv{n}.bias"], padding=1)
        if norm:
            y = F.batch_norm(y, s[f"{norm}.running_mean"], s[f"{norm}.running_var"], s[f"{norm}.weight"],
                             s[f"{norm}.bias"], training=False, eps=1e-5)
        up = F.interpolate(y, scale_factor=2, mode="trilinear", align_corners=False)
        h = torch.relu(F.conv_transpose3d(y, s[f"decoder.sk{n}.weight"], s[f"decoder.sk{n}.bias"], stride=2,
                                          padding=1, output_padding=1) + up)
    return F.conv3d(h, s["decoder.linear_down.weight"], s["decoder.linear_down.bias"])


def test_an_imported_pvae_computes_what_the_authors_forward_pass_computes(tmp_path):
    from poclab.models.checkpoint import load_checkpoint

    config = authors_small_config()  # 8^3 tiles: 3 encoder stages, decoder layers conv5 (BN) and conv4 (none)
    state = random_state(pvae_layout(config.vae), seed=3)
    source = write_lightning(tmp_path / "pvae.ckpt", state | {"vae_loss.logvar": torch.tensor(0.2)})
    ckpt = load_checkpoint(import_weights(source, "pvae", tmp_path / "pvae.pt", config=config), "pvae")
    assert ckpt.config.vae == authors_config(config).vae and ckpt.extra["imported_from"] == "authors"
    assert ckpt.extra["source_step"] == 1234 and "norm_first" not in ckpt.extra
    model = ckpt.model.eval()
    generator = torch.Generator().manual_seed(4)
    x = torch.randn(5, 1, 8, 8, 8, generator=generator) * 0.3
    with torch.no_grad():
        rows = their_rows(their_encoder(state, x, stages=3))  # [5 * 8, 3]
        posterior = model.encode(x)
        # their token is the flat buffer of a tile's rows (position by position); poclab's reads the same numbers
        torch.testing.assert_close(model.encode_tiles(x[:, 0]), rows.reshape(5, -1), atol=1e-5, rtol=1e-5)
        expected = their_decoder(state, rows, [(5, "decoder.batchnorm3d5"), (4, None)])
        torch.testing.assert_close(model.decode(posterior.mode()), expected, atol=1e-5, rtol=1e-5)
        z = torch.randn(40, 3, generator=generator)  # any rows decode as theirs do
        torch.testing.assert_close(model.decode_tokens(z.reshape(5, -1)), their_decoder(
            state, z, [(5, "decoder.batchnorm3d5"), (4, None)])[:, 0], atol=1e-5, rtol=1e-5)


def test_the_paper_layout_maps_onto_the_authors_pvae_shape_for_shape():
    from poclab.models.pvae import PVAE

    config = authors_config()
    mapped = map_pvae(random_state(pvae_layout(config.vae), device="meta"), config.vae)
    with torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in PVAE(config.vae).state_dict().items()}
    assert {k: tuple(v.shape) for k, v in mapped.items()} == expected
    # poclab's convs before a BatchNorm have no bias (folded into its running mean): theirs have one each
    theirs = sum(math.prod(s) for k, s in pvae_layout(config.vae).items() if not k.endswith(("running_mean",
                                                                                             "running_var", "tracked")))
    ours = sum(math.prod(s) for k, s in expected.items() if not k.endswith(("running_mean", "running_var", "tracked")))
    folded = sum(s[0] for k, s in pvae_layout(config.vae).items()
                 if k.endswith("conv.0.bias") or k in ("decoder.conv7.bias", "decoder.conv6.bias", "decoder.conv5.bias"))
    assert theirs == 60_382_465 and ours == theirs - folded


def test_the_imported_pair_completes_a_shape(tmp_path):
    """Their P-VAE and their SLT, imported with --vae, load as a completer and complete; their own SLT forward pass
    on their P-VAE's tokens gives the tokens poclab's completer decodes."""
    from completion_helpers import sphere_grid
    from poclab.complete.completer import Completer
    from poclab.models.masks import task_mask

    config = authors_small_config()
    pvae_state, slt_state = random_state(pvae_layout(config.vae), seed=5), random_state(slt_layout(config), seed=6)
    vae = import_weights(write_lightning(tmp_path / "pvae.ckpt", pvae_state), "pvae", tmp_path / "pvae.pt",
                         config=config)
    slt = import_weights(write_lightning(tmp_path / "slt.ckpt", slt_state), "slt", tmp_path / "slt.pt", vae=vae,
                         config=config)
    completer = Completer.from_checkpoints(vae, slt, preset="paper")
    sdf, mask = sphere_grid(32, 0.5), task_mask("Half", 4)
    result = completer.complete(sdf, mask)
    assert result.sdf.shape == (32, 32, 32) and bool(torch.isfinite(torch.from_numpy(result.sdf)).all())
    tokens = completer.encode_grid(sdf, which=~mask)  # [64, 24], zeros at the unknown tiles
    with torch.no_grad():
        expected = their_slt(slt_state, tokens[None], torch.from_numpy(mask)[None], heads=2, layers=2)[0]
    torch.testing.assert_close(completer.predict_tokens(tokens, mask), expected, atol=1e-4, rtol=1e-4)


def test_the_paper_pvae_layout_has_their_names_and_parameter_count():
    layout = pvae_layout(ModelConfig.preset("paper").vae)
    assert layout["encoder.convblock10_1.conv.0.weight"] == (512, 512, 3, 3, 3)
    assert layout["encoder.conv11.weight"] == (1024, 512, 1, 1, 1)
    assert layout["decoder.sk6.weight"] == (256, 256, 3, 3, 3) and "decoder.batchNorm3d4.weight" not in layout
    params = sum(math.prod(s) for k, s in layout.items() if not k.endswith(("running_mean", "running_var", "tracked")))
    assert 60e6 < params < 66e6  # the paper's 62.6M P-VAE


def test_an_slt_of_theirs_refuses_a_pvae_of_poclab_s_architecture(tmp_path):
    from poclab.models.checkpoint import save_checkpoint
    from poclab.models.pvae import PVAE

    config = authors_small_config()
    vae = save_checkpoint(tmp_path / "pvae.pt", PVAE(config.vae), config, "pvae")  # poclab's layout, not theirs
    source = write_lightning(tmp_path / "slt.ckpt", random_state(slt_layout(config)))
    with pytest.raises(CheckpointError, match="not a P-VAE imported from the authors' code") as info:
        import_weights(source, "slt", tmp_path / "slt.pt", vae=vae, config=config)
    assert "\n" not in str(info.value) and not (tmp_path / "slt.pt").exists()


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
