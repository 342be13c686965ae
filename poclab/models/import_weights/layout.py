"""What the authors' checkpoints hold: reading a file safely, their tensor names and shapes per configuration, and
the checks that name the first key or shape that does not fit (see :mod:`poclab.models.import_weights`)."""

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
from poclab.models.config import AUTHORS_PVAE, LATENT_SIZE, ModelConfig, PVAEConfig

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

def authors_config(config: ModelConfig | None = None) -> ModelConfig:
    """``config`` (default: the ``paper`` preset) as the authors' code builds it: the P-VAE of
    :data:`~poclab.models.config.AUTHORS_PVAE` and the SLT's post-LayerNorm layers. An SLT of theirs reads the
    latents of their P-VAE, so both kinds of import share it."""
    config = config or ModelConfig.preset("paper")
    return dataclasses.replace(config, vae=dataclasses.replace(config.vae, **AUTHORS_PVAE),
                               slt=dataclasses.replace(config.slt, norm_first=False))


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
