"""Their tensors as poclab's: the SLT's positional columns reordered and folded, the P-VAE's BatchNorms folded, and
:func:`import_weights`, which reads, checks, maps and writes (see :mod:`poclab.models.import_weights`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from poclab.errors import CheckpointError
from poclab.models.config import ModelConfig, PVAEConfig

from poclab.models.import_weights.layout import (
    _position_labels,
    _position_values,
    AUTHORS_REPOSITORY,
    KINDS,
    POSITION_TOLERANCE,
    authors_config,
    read_authors_file,
    _pvae_names,
    slt_layout,
    check_layout,
    check_hyper_parameters,
)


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
    """poclab's P-VAE state dict, for ``vae`` of :func:`authors_config`, from their P-VAE tensors (checked with
    :func:`check_layout` first):

    - encoder stage s (``encoder.layers.{2s}``): ConvBlock i <- their i-th ConvBlock of the stage, conv bias folded
      into the BatchNorm's running mean; ``skip`` <- ``conv_map*``;
    - downsampling conv before stage s (``encoder.layers.{2s-1}.conv``) <- ``sk{2s}``;
    - final 1x1 conv (``encoder.layers.{2S-1}``) <- ``conv{2S+1}``, mean channels first as in theirs;
    - decoder layer l: ``conv`` <- ``conv{n}`` (n = 7, 6, 5, 4 for the paper), ``norm`` <- ``batch[nN]orm3d{n}``
      with the conv bias folded in (the last layer has no BatchNorm in theirs: its conv keeps the bias),
      ``transposed`` <- ``sk{n}``;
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
            out[f"{ours}.conv.bias"] = state[f"{layer['conv']}.bias"].float()
        for p in ("weight", "bias"):  # [c, c, 3, 3, 3]: ConvTranspose3d keeps [in, out, ...], here in = out
            out[f"{ours}.transposed.{p}"] = state[f"{layer['transposed']}.{p}"].float()
    last = f"decoder.layers.{len(names['layers'])}"
    out[f"{last}.weight"], out[f"{last}.bias"] = (state[f"{names['out']}.{p}"].float() for p in ("weight", "bias"))
    return out


# --- the import ---------------------------------------------------------------------------------------------------

def import_weights(source: str | Path, kind: str, out: str | Path, vae: str | Path | None = None,
                   config: ModelConfig | None = None) -> Path:
    """Write the poclab checkpoint ``out`` of ``kind`` from the authors' checkpoint ``source``; returns its path.

    ``config`` defaults to the ``paper`` preset, built as the authors' code builds it (:func:`authors_config`).
    ``vae``, for an SLT, is the poclab P-VAE checkpoint it reads: its SHA-256 is recorded as ``pvae_sha256``, which
    the completer then checks; without it nothing is recorded and any P-VAE of the preset is accepted.
    """
    from poclab.models.checkpoint import build_model, file_sha256, load_checkpoint, save_checkpoint

    if kind not in KINDS:
        raise CheckpointError(f"unknown kind {kind!r}; use one of {', '.join(KINDS)}")
    if vae is not None and kind != "slt":
        raise CheckpointError("--vae names the P-VAE an SLT reads; it applies to --kind slt only")
    config = authors_config(config)
    state, hyper, step = read_authors_file(source)
    check_hyper_parameters(hyper, kind, config)
    check_layout(state, kind, config)
    extra: dict[str, Any] = {"imported_from": "authors", "authors_repository": AUTHORS_REPOSITORY,
                             "source_file": Path(source).name, "source_sha256": file_sha256(source),
                             "source_step": step}
    if kind == "slt":
        extra["norm_first"] = config.slt.norm_first
    if vae is not None:
        pvae = load_checkpoint(vae, "pvae", expect_preset=config.name, expect_resolution=config.resolution)
        if pvae.config.vae != config.vae:
            raise CheckpointError(f"--vae {vae} is not a P-VAE imported from the authors' code (its architecture "
                                  "differs); an SLT of theirs reads their P-VAE's latents: import that with "
                                  "--kind pvae and pass it")
        extra["pvae_sha256"] = file_sha256(vae)
    mapped = map_slt(state, config) if kind == "slt" else map_pvae(state, config.vae)
    model = build_model(kind, config)
    try:
        model.load_state_dict(mapped, strict=True)
    except RuntimeError as exc:  # a gap in the table above, not in the file: the file was checked
        raise CheckpointError(f"the mapped weights do not fit poclab's {kind.upper()} "
                              f"({str(exc).splitlines()[0]})") from None
    return save_checkpoint(out, model, config, kind, step, None, extra)
