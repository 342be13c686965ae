"""Import the P-VAE and SLT checkpoints of the authors' public code into poclab checkpoints of the ``paper`` preset.

The authors' code (https://github.com/cgtuebingen/poc-slt, PyTorch Lightning) saves Lightning checkpoints: a dict
whose ``state_dict`` holds the weights under the attribute names of their LightningModules, and whose
``hyper_parameters`` repeat their command-line settings. This module reads such a file without running code
(``torch.load(weights_only=True)``), checks every tensor name and shape against the layout their code gives the
paper preset, renames and rearranges the tensors into poclab's modules and writes a poclab checkpoint with
:func:`~poclab.models.checkpoint.save_checkpoint`. Their code is GPL-licensed; only facts about it (names, shapes,
layer order, the positional encoding) are used here, described in ``docs/import_weights.md``.

The mapping is a table: :func:`slt_layout` and :func:`pvae_layout` list their names and shapes for a
configuration, :func:`map_slt` and :func:`map_pvae` give poclab's tensors. Any difference between a file and the
layout is one :class:`~poclab.errors.CheckpointError` line naming the first key or shape that does not fit.

SLT. Their transformer is a ``torch.nn.TransformerEncoder`` of post-LayerNorm layers (``norm_first=False``) with a
final LayerNorm, so the imported SLT is the paper preset with ``slt.norm_first=False`` (:func:`authors_config`);
every other size agrees. Their input is ``[positional encoding, token map]``, poclab's ``[token map, positional
encoding]``, and their positional encoding interleaves sin and cos channels where poclab's puts all sines first:
both are a reordering of the columns of the first linear map, done exactly. Where the token size is no multiple of
6 the two encodings keep a few different channels of the lowest frequencies; a kept channel of theirs that poclab
lacks is nearly constant over the 4 x 4 x 4 grid and goes into the bias (at the paper's 4096 channels the residual
is below 1e-7; a configuration where it would exceed 1e-6 is refused).

P-VAE. Their encoder and decoder compute another function than poclab's :class:`~poclab.models.pvae.PVAE`
(:data:`PVAE_GAPS`): their downsampling max-pool has kernel 3 and padding 1, and their decoder's transposed
convolution reads the output of the layer's conv and BatchNorm rather than the layer's input. The tensors that have
a counterpart are mapped (:func:`map_pvae`: conv biases folded into the BatchNorm statistics, the last decoder layer,
which has no BatchNorm in their code, given an identity one), but :func:`import_weights` refuses to write a P-VAE
that would not compute their function.
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from poclab.errors import CheckpointError
from poclab.models.config import LATENT_SIZE, ModelConfig, PVAEConfig

AUTHORS_REPOSITORY = "https://github.com/cgtuebingen/poc-slt"
KINDS = ("pvae", "slt")
BN_EPS = 1e-5  # torch's BatchNorm3d default, used by both codes
POSITION_TOLERANCE = 1e-6  # largest residual of a positional channel folded into a bias

# Leading names that wrappers add to every key: DistributedDataParallel, torch.compile.
WRAPPER_PREFIXES = ("module.", "_orig_mod.")
# Tensors of their modules that poclab has no use for, by kind: the SLT module keeps a frozen copy of the P-VAE
# decoder (fdecoder) and, with positional-encodings 6, the frequencies of its encoding (checked, then dropped); the
# P-VAE module keeps the learned log-variance of its loss.
IGNORED = {
    "slt": (re.compile(r"f(de|en)coder\."), re.compile(r"positional_encoder_3d\.")),
    "pvae": (re.compile(r"vae_loss\."),),
}
INV_FREQ_KEY = "positional_encoder_3d.positional_encoder.inv_freq"
# The settings of their training scripts that fix the architecture, and where a ModelConfig keeps them.
HYPER_PARAMETERS = {
    "slt": {"latent_dim": lambda c: c.vae.latent_channels, "layers": lambda c: c.slt.layers,
            "dim_size": lambda c: c.slt.width, "heads": lambda c: c.slt.heads,
            "resolution": lambda c: c.resolution, "target_resolution": lambda c: c.tile_size},
    "pvae": {"latent_dim": lambda c: c.vae.latent_channels, "target_resolution": lambda c: c.tile_size},
}

PVAE_GAPS = (
    "their encoder downsamples with MaxPool3d(kernel 3, stride 2, padding 1) where poclab's uses kernel 2",
    "their decoder layers feed the transposed convolution (sk*, out -> out channels) with the conv + BatchNorm output "
    "where poclab's feed it the layer input (in -> out channels)",
)


def authors_config(config: ModelConfig | None = None) -> ModelConfig:
    """``config`` (default: the ``paper`` preset) with the SLT's post-LayerNorm layers of the authors' code."""
    config = config or ModelConfig.preset("paper")
    return dataclasses.replace(config, slt=dataclasses.replace(config.slt, norm_first=False))


# --- reading their file -------------------------------------------------------------------------------------------

def read_authors_file(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any], int]:
    """(state dict with wrapper prefixes removed, hyper-parameters or {}, global step or 0) of a file of theirs.

    Takes a Lightning checkpoint (``state_dict``), a dict with a ``model`` state dict, or a bare state dict.
    """
    from poclab.models.checkpoint import _refused_content  # the safe loader's own diagnosis of a refused pickle

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist or is no file; pass the .ckpt file of the authors' code")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True, mmap=_is_zip(path))
    except Exception as exc:
        refused = _refused_content(path, exc)
        if refused is not None:
            raise CheckpointError(f"{path} was refused by the safe (weights-only) loader: {refused}; nothing in it "
                                  "was run. Save its state_dict alone with torch.save in a trusted environment and "
                                  "import that file") from None
        raise CheckpointError(f"{path} is truncated or not a torch file ({type(exc).__name__}); pass the .ckpt "
                              "file of the authors' code") from None
    if isinstance(payload, dict) and payload.get("format") == "poclab-checkpoint":
        raise CheckpointError(f"{path} is already a poclab checkpoint; pass it to --checkpoint/--vae directly")
    hyper = payload.get("hyper_parameters") if isinstance(payload, dict) else None
    step = payload.get("global_step") if isinstance(payload, dict) else None
    state = None
    if isinstance(payload, dict):
        for key in ("state_dict", "model"):
            if isinstance(payload.get(key), dict):
                state = payload[key]
                break
        else:
            state = payload
    if not isinstance(state, dict) or not state or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                                           for k, v in state.items()):
        raise CheckpointError(f"{path} holds no state dict of named tensors (looked for 'state_dict', 'model' and a "
                              "bare state dict); pass a checkpoint of the authors' code")
    step = step if isinstance(step, int) and not isinstance(step, bool) and step >= 0 else 0
    return strip_prefixes(state), dict(hyper) if isinstance(hyper, dict) else {}, step


def _is_zip(path: Path) -> bool:
    import zipfile

    return zipfile.is_zipfile(path)  # torch maps only files of its zip format


def strip_prefixes(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Keys without the ``module.``/``_orig_mod.`` prefixes of wrappers, and without a ``model.`` that all share."""
    out = {}
    for key, value in state.items():
        changed = True
        while changed:
            changed = False
            for prefix in WRAPPER_PREFIXES:
                if key.startswith(prefix):
                    key, changed = key[len(prefix):], True
        out[key] = value
    if out and all(k.startswith("model.") for k in out):
        out = {k[len("model."):]: v for k, v in out.items()}
    return out


# --- their layouts ------------------------------------------------------------------------------------------------

def _bn(prefix: str, channels: int) -> dict[str, tuple[int, ...]]:
    return {f"{prefix}.weight": (channels,), f"{prefix}.bias": (channels,), f"{prefix}.running_mean": (channels,),
            f"{prefix}.running_var": (channels,), f"{prefix}.num_batches_tracked": ()}


def _pvae_names(vae: PVAEConfig) -> dict[str, Any]:
    """The module names of their P-VAE for ``vae``: encoder stages, downsampling convs, decoder layers.

    Their encoder numbers its ConvBlocks two per number (``convblock3``, ``convblock3_1``, ``convblock4``,
    ``convblock4_1`` for the second stage), the stride-2 conv and the 1x1 skip conv of a stage by the last of
    those numbers; the decoder numbers its layers downwards from 7 (for the paper's four) to 4.
    """
    if vae.blocks_per_stage != 4:
        raise CheckpointError(f"the authors' P-VAE has 4 ConvBlocks per encoder stage; this configuration has "
                              f"{vae.blocks_per_stage}")
    stages = []
    in_channels = 1
    for s, channels in enumerate(vae.encoder_channels):
        a, b = 2 * s + 1, 2 * s + 2
        stages.append({
            "blocks": [f"encoder.convblock{a}", f"encoder.convblock{a}_1", f"encoder.convblock{b}",
                       f"encoder.convblock{b}_1"],
            "down": f"encoder.sk{2 * s}" if s > 0 else None,
            "skip": f"encoder.conv_map{b}" if in_channels not in (1, channels) else None,
            "in": in_channels, "out": channels,
        })
        in_channels = channels
    final = f"encoder.conv{2 * len(stages) + 1}"
    layers = []
    count = len(vae.decoder_channels)
    in_channels = vae.latent_channels
    for index, channels in enumerate(vae.decoder_channels):
        n = count + 3 - index
        norm = None if index == count - 1 else (f"decoder.batchnorm3d{n}" if index == 0 else f"decoder.batchNorm3d{n}")
        layers.append({"conv": f"decoder.conv{n}", "norm": norm, "transposed": f"decoder.sk{n}",
                       "in": in_channels, "out": channels})
        in_channels = channels
    return {"stages": stages, "final": final, "layers": layers, "out": "decoder.linear_down", "last": in_channels}


def pvae_layout(vae: PVAEConfig) -> dict[str, tuple[int, ...]]:
    """Their P-VAE's tensor names and shapes for ``vae``, in their module order."""
    names = _pvae_names(vae)
    layout: dict[str, tuple[int, ...]] = {}
    for stage in names["stages"]:
        c_in, c = stage["in"], stage["out"]
        if stage["down"]:
            layout |= {f"{stage['down']}.weight": (c_in, c_in, 3, 3, 3), f"{stage['down']}.bias": (c_in,)}
        for i, block in enumerate(stage["blocks"]):
            layout |= {f"{block}.conv.0.weight": (c, c_in if i == 0 else c, 3, 3, 3), f"{block}.conv.0.bias": (c,)}
            layout |= _bn(f"{block}.conv.1", c)
        if stage["skip"]:
            layout |= {f"{stage['skip']}.weight": (c, c_in, 1, 1, 1), f"{stage['skip']}.bias": (c,)}
    last = names["stages"][-1]["out"]
    layout |= {f"{names['final']}.weight": (2 * vae.latent_channels, last, 1, 1, 1),
               f"{names['final']}.bias": (2 * vae.latent_channels,)}
    for layer in names["layers"]:
        c_in, c = layer["in"], layer["out"]
        layout |= {f"{layer['conv']}.weight": (c, c_in, 3, 3, 3), f"{layer['conv']}.bias": (c,)}
        if layer["norm"]:
            layout |= _bn(layer["norm"], c)
        layout |= {f"{layer['transposed']}.weight": (c, c, 3, 3, 3), f"{layer['transposed']}.bias": (c,)}
    layout |= {f"{names['out']}.weight": (1, names["last"], 1, 1, 1), f"{names['out']}.bias": (1,)}
    return layout


def slt_layout(config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Their SLT module's tensor names and shapes for ``config`` (the frozen P-VAE copy left out)."""
    d, w, f = config.slt.token_dim, config.slt.width, config.slt.ff_dim
    layout = {
        "constant_learnable_mask_tensors": (config.vae.latent_channels, LATENT_SIZE, LATENT_SIZE, LATENT_SIZE),
        "redundant_mapping.weight": (d, d), "redundant_mapping.bias": (d,),
        "mapping_down.weight": (w, 2 * d), "mapping_down.bias": (w,),
    }
    for i in range(config.slt.layers):
        p = f"regular_transformer.layers.{i}"
        layout |= {f"{p}.self_attn.in_proj_weight": (3 * w, w), f"{p}.self_attn.in_proj_bias": (3 * w,),
                   f"{p}.self_attn.out_proj.weight": (w, w), f"{p}.self_attn.out_proj.bias": (w,),
                   f"{p}.linear1.weight": (f, w), f"{p}.linear1.bias": (f,),
                   f"{p}.linear2.weight": (w, f), f"{p}.linear2.bias": (w,),
                   f"{p}.norm1.weight": (w,), f"{p}.norm1.bias": (w,),
                   f"{p}.norm2.weight": (w,), f"{p}.norm2.bias": (w,)}
    layout |= {"regular_transformer.norm.weight": (w,), "regular_transformer.norm.bias": (w,),
               "mapping_up.weight": (d, w), "mapping_up.bias": (d,)}
    return layout


def check_layout(state: dict[str, torch.Tensor], kind: str, config: ModelConfig) -> None:
    """CheckpointError naming the first key of ``state`` (in file order) that their ``kind`` layout for ``config``
    does not hold or holds with another shape, then the first key of the layout that ``state`` lacks."""
    layout = slt_layout(config) if kind == "slt" else pvae_layout(config.vae)
    try:
        other = pvae_layout(config.vae) if kind == "slt" else slt_layout(config)
    except CheckpointError:  # a configuration the other layout does not cover: no hint
        other = {}
    what = f"the {config.name} preset"
    for key, value in state.items():
        if key in layout:
            if tuple(value.shape) != layout[key]:
                raise CheckpointError(f"key {key!r} has shape {list(value.shape)} where {what} expects "
                                      f"{list(layout[key])}; the file is of another size than the paper's model")
            if not (value.is_floating_point() or key.endswith("num_batches_tracked")):
                raise CheckpointError(f"key {key!r} holds {value.dtype} numbers where {what} expects floats")
        elif not any(pattern.match(key) for pattern in IGNORED[kind]):
            hint = (f"; it looks like a {'pvae' if kind == 'slt' else 'slt'} checkpoint: pass --kind "
                    f"{'pvae' if kind == 'slt' else 'slt'}") if key in other else ""
            raise CheckpointError(f"key {key!r} is no part of the authors' {kind.upper()} layout for {what}{hint}")
    for key in layout:
        if key not in state:
            raise CheckpointError(f"no tensor for {key!r}: the file lacks a part of the authors' {kind.upper()} "
                                  f"layout for {what}")
    if kind == "slt" and INV_FREQ_KEY in state:
        _check_frequencies(state[INV_FREQ_KEY], config.slt.token_dim)


def check_hyper_parameters(hyper: dict[str, Any], kind: str, config: ModelConfig) -> None:
    """CheckpointError for the first architecture setting of their training run that differs from ``config``."""
    for name, expected in HYPER_PARAMETERS[kind].items():
        value = hyper.get(name)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value != expected(config):
            raise CheckpointError(f"the file was trained with {name}={value} where the {config.name} preset has "
                                  f"{expected(config)}")


# --- positional encodings -----------------------------------------------------------------------------------------

def _per_axis(channels: int) -> int:
    return 2 * math.ceil(channels / 6)


def _position_labels(channels: int, interleaved: bool) -> list[tuple[int, int, int]]:
    """(axis, 0 for sin | 1 for cos, frequency index) of each channel of a 3D sinusoidal encoding.

    Both codes give each axis ``c = 2 * ceil(channels / 6)`` channels of the frequencies 10000^(-2m/c) and cut the
    concatenation of the three axes to ``channels``; theirs (positional-encodings 6) alternates sin and cos of each
    frequency, poclab's (:mod:`poclab.models.positional`) lists the c/2 sines, then the c/2 cosines.
    """
    c = _per_axis(channels)
    labels = []
    for axis in range(3):
        for k in range(c):
            labels.append((axis, k % 2, k // 2) if interleaved else (axis, int(k >= c // 2), k % (c // 2)))
    return labels[:channels]


def _position_values(label: tuple[int, int, int], channels: int, coords: np.ndarray) -> np.ndarray:
    axis, func, m = label
    angle = coords[:, axis] * 10000.0 ** (-2.0 * m / _per_axis(channels))
    return np.cos(angle) if func else np.sin(angle)


def _check_frequencies(inv_freq: torch.Tensor, channels: int) -> None:
    c = _per_axis(channels)
    expected = 10000.0 ** (-np.arange(0, c, 2) / c)
    if tuple(inv_freq.shape) != expected.shape or not np.allclose(inv_freq.float().numpy(), expected, rtol=1e-5):
        raise CheckpointError(f"key {INV_FREQ_KEY!r} holds other frequencies than the 3D sinusoidal encoding of "
                              f"{channels} channels that poclab assumes")


def _map_down(weight: torch.Tensor, bias: torch.Tensor, config: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Their first linear map (input ``[their encoding, token map]``) as poclab's (``[token map, its encoding]``)."""
    from poclab.geometry.tiles import tile_coords

    d = config.slt.token_dim
    theirs = {label: i for i, label in enumerate(_position_labels(d, interleaved=True))}
    ours = _position_labels(d, interleaved=False)
    out = torch.zeros_like(weight)
    out[:, :d] = weight[:, d:]  # the token map's columns
    for j, label in enumerate(ours):
        i = theirs.pop(label, None)
        if i is not None:
            out[:, d + j] = weight[:, i]
    bias = bias.clone()
    coords = tile_coords(config.tiles_per_axis).astype(np.float64)
    for label, i in theirs.items():  # kept by their encoding, dropped by poclab's: nearly constant on the grid
        values = _position_values(label, d, coords)
        residual = float(np.abs(values - values.mean()).max())
        if residual > POSITION_TOLERANCE:
            raise CheckpointError(f"positional channel {i} of the authors' encoding ({'cos' if label[1] else 'sin'} "
                                  f"of frequency {label[2]}, axis {label[0]}) has no counterpart in poclab's encoding "
                                  f"of {d} channels and varies by {residual:.2g} over the grid; this token size "
                                  "cannot be imported exactly")
        bias = bias + weight[:, i] * float(values.mean())
    return out, bias


# --- the mappings -------------------------------------------------------------------------------------------------

def map_slt(state: dict[str, torch.Tensor], config: ModelConfig) -> dict[str, torch.Tensor]:
    """poclab's SLT state dict from their SLT tensors (checked with :func:`check_layout` first).

    ========================================  ====================================  =================================
    theirs                                    poclab                                how
    ========================================  ====================================  =================================
    constant_learnable_mask_tensors [C,2,2,2]  mask_token [C*8]                      flattened channel-major
    redundant_mapping                         embed.token                           as is
    mapping_down [W, 2D]                      embed.down [W, 2D]                    column blocks swapped, positional
                                                                                    columns reordered (and folded)
    regular_transformer.layers.i.*            blocks.layers.i.*                     as is (post-LayerNorm layers)
    regular_transformer.norm                  norm                                  as is
    mapping_up                                up                                    as is
    ========================================  ====================================  =================================
    """
    f32 = {k: v.float() for k, v in state.items() if k in slt_layout(config)}
    out = {"mask_token": f32["constant_learnable_mask_tensors"].reshape(-1),  # = tokens_from_latents
           "embed.token.weight": f32["redundant_mapping.weight"], "embed.token.bias": f32["redundant_mapping.bias"]}
    out["embed.down.weight"], out["embed.down.bias"] = _map_down(f32["mapping_down.weight"], f32["mapping_down.bias"],
                                                                 config)
    for key, value in f32.items():
        if key.startswith("regular_transformer.layers."):
            out["blocks." + key[len("regular_transformer."):]] = value
    out |= {"norm.weight": f32["regular_transformer.norm.weight"], "norm.bias": f32["regular_transformer.norm.bias"],
            "up.weight": f32["mapping_up.weight"], "up.bias": f32["mapping_up.bias"]}
    return out


def _fold_bn(state: dict[str, torch.Tensor], conv: str, norm: str, ours: str) -> dict[str, torch.Tensor]:
    """Their conv (with bias) + BatchNorm as poclab's bias-free conv + BatchNorm: BN(Wx + b) has the running mean
    shifted by b (exact in eval mode; in training mode the batch mean absorbs b anyway)."""
    return {f"{ours}.weight": state[f"{norm}.weight"].float(), f"{ours}.bias": state[f"{norm}.bias"].float(),
            f"{ours}.running_mean": state[f"{norm}.running_mean"].float() - state[f"{conv}.bias"].float(),
            f"{ours}.running_var": state[f"{norm}.running_var"].float(),
            f"{ours}.num_batches_tracked": state[f"{norm}.num_batches_tracked"].long()}


def map_pvae(state: dict[str, torch.Tensor], vae: PVAEConfig) -> dict[str, torch.Tensor]:
    """poclab's P-VAE tensors that have a counterpart in theirs (checked with :func:`check_layout` first).

    Every key but the decoder's ``transposed`` weights, which have none (:data:`PVAE_GAPS`):

    - encoder stage s (``encoder.layers.{2s}``): ConvBlock i <- their i-th ConvBlock of the stage, conv bias folded
      into the BatchNorm's running mean; ``skip`` <- ``conv_map*``;
    - downsampling conv before stage s (``encoder.layers.{2s-1}.conv``) <- ``sk{2s}``;
    - final 1x1 conv (``encoder.layers.{2S-1}``) <- ``conv{2S+1}``, mean channels first as in theirs;
    - decoder layer l: ``conv`` <- ``conv{n}`` (n = 7, 6, 5, 4 for the paper), ``norm`` <- ``batch[nN]orm3d{n}``
      with the conv bias folded in, or for the last layer, which has no BatchNorm in theirs, an identity BatchNorm
      (eval mode) whose shift is the conv bias;
    - the final 1x1 conv (``decoder.layers.{L}``) <- ``linear_down``.
    """
    names = _pvae_names(vae)
    out: dict[str, torch.Tensor] = {}
    for s, stage in enumerate(names["stages"]):
        if stage["down"]:
            out[f"encoder.layers.{2 * s - 1}.conv.weight"] = state[f"{stage['down']}.weight"].float()
            out[f"encoder.layers.{2 * s - 1}.conv.bias"] = state[f"{stage['down']}.bias"].float()
        ours = f"encoder.layers.{2 * s}"
        for i, block in enumerate(stage["blocks"]):
            out[f"{ours}.blocks.{i}.0.weight"] = state[f"{block}.conv.0.weight"].float()
            out |= _fold_bn(state, f"{block}.conv.0", f"{block}.conv.1", f"{ours}.blocks.{i}.1")
        if stage["skip"]:
            out[f"{ours}.skip.weight"] = state[f"{stage['skip']}.weight"].float()
            out[f"{ours}.skip.bias"] = state[f"{stage['skip']}.bias"].float()
    final = f"encoder.layers.{2 * len(names['stages']) - 1}"
    out[f"{final}.weight"], out[f"{final}.bias"] = (state[f"{names['final']}.{p}"].float() for p in ("weight", "bias"))
    for index, layer in enumerate(names["layers"]):
        ours = f"decoder.layers.{index}"
        out[f"{ours}.conv.weight"] = state[f"{layer['conv']}.weight"].float()
        if layer["norm"]:
            out |= _fold_bn(state, layer["conv"], layer["norm"], f"{ours}.norm")
        else:
            c = layer["out"]
            out |= {f"{ours}.norm.weight": torch.ones(c), f"{ours}.norm.bias": state[f"{layer['conv']}.bias"].float(),
                    f"{ours}.norm.running_mean": torch.zeros(c),
                    f"{ours}.norm.running_var": torch.full((c,), 1.0 - BN_EPS),
                    f"{ours}.norm.num_batches_tracked": torch.tensor(0)}
    last = f"decoder.layers.{len(names['layers'])}"
    out[f"{last}.weight"], out[f"{last}.bias"] = (state[f"{names['out']}.{p}"].float() for p in ("weight", "bias"))
    return out


# --- the import ---------------------------------------------------------------------------------------------------

def import_weights(source: str | Path, kind: str, out: str | Path, vae: str | Path | None = None,
                   config: ModelConfig | None = None) -> Path:
    """Write the poclab checkpoint ``out`` of ``kind`` from the authors' checkpoint ``source``; returns its path.

    ``config`` defaults to the ``paper`` preset (the SLT gets their post-LayerNorm layers, :func:`authors_config`).
    ``vae``, for an SLT, is the poclab P-VAE checkpoint it reads: its SHA-256 is recorded as ``pvae_sha256``, which
    the completer then checks; without it nothing is recorded and any P-VAE of the preset is accepted.
    """
    from poclab.models.checkpoint import build_model, file_sha256, load_checkpoint, save_checkpoint

    if kind not in KINDS:
        raise CheckpointError(f"unknown kind {kind!r}; use one of {', '.join(KINDS)}")
    if vae is not None and kind != "slt":
        raise CheckpointError("--vae names the P-VAE an SLT reads; it applies to --kind slt only")
    config = authors_config(config) if kind == "slt" else (config or ModelConfig.preset("paper"))
    state, hyper, step = read_authors_file(source)
    check_hyper_parameters(hyper, kind, config)
    check_layout(state, kind, config)
    if kind == "pvae":
        map_pvae(state, config.vae)  # every counterpart is checked before the refusal below
        raise CheckpointError(f"{source} fits the authors' P-VAE layout, but poclab's P-VAE computes another function "
                              f"({'; '.join(PVAE_GAPS)}), so it cannot run these weights; see docs/import_weights.md")
    extra: dict[str, Any] = {"imported_from": "authors", "authors_repository": AUTHORS_REPOSITORY,
                             "source_file": Path(source).name, "source_sha256": file_sha256(source),
                             "source_step": step, "norm_first": config.slt.norm_first}
    if vae is not None:
        pvae = load_checkpoint(vae, "pvae", expect_preset=config.name, expect_resolution=config.resolution)
        if pvae.config.vae != config.vae:
            raise CheckpointError(f"--vae {vae} holds a P-VAE of another architecture than preset {config.name!r}'s")
        extra["pvae_sha256"] = file_sha256(vae)
    mapped = map_slt(state, config)
    model = build_model(kind, config)
    try:
        model.load_state_dict(mapped, strict=True)
    except RuntimeError as exc:  # a gap in the table above, not in the file: the file was checked
        raise CheckpointError(f"the mapped weights do not fit poclab's SLT ({str(exc).splitlines()[0]})") from None
    return save_checkpoint(out, model, config, kind, step, None, extra)
