"""Function-preserving depth growth of an SLT: more layers, the same function (the "deeper" step of Net2Net).

``poclab train slt --init CKPT`` uses it when CKPT has fewer layers than the preset, so that a deeper SLT goes on
from what a shallower one has learned instead of starting over (the model card says how the shipped SLT used it).
Not part of the paper.
"""

from __future__ import annotations

import copy
from dataclasses import replace

from torch import nn

from poclab.errors import ConfigError
from poclab.models.slt import SLT


def grow_depth(model: SLT, layers: int) -> SLT:
    """A copy of ``model`` with ``layers`` encoder layers that computes the same function (function-preserving growth).

    The old layers keep their weights and order. New layers go in after every ``old / new``-th old layer, so a new
    one always comes last (4 -> 6: old, old, new, old, old, new), and start as the identity: in a pre-LayerNorm
    layer, ``x + attn(norm(x))`` and ``x + ff(norm(x))`` are ``x`` when the attention's output projection and the
    feed-forward's second linear map are zero (the zero-initialised residual branch of Net2Net's "deeper" step).
    Training then grows the new capacity from the function already learned instead of from random weights.

    Same outputs in eval mode; in train mode the same in distribution (the new layers draw their own dropout). The
    copy is on ``model``'s device and dtype and in its training mode. Uses the global torch RNG for the new layers'
    weights: seed it for a reproducible result.
    """
    config = model.config
    old = len(model.blocks.layers)
    if old < 1 or layers < old:
        raise ConfigError(f"cannot grow an SLT of {old} layers to {layers}; give at least {max(old, 1)}")
    if not config.norm_first:
        raise ConfigError("only pre-LayerNorm SLTs (norm_first=True) can grow: a post-norm layer is never the identity")
    reference = next(model.parameters())
    grown = SLT(replace(config, layers=layers)).to(device=reference.device, dtype=reference.dtype)
    outside = {k: v for k, v in model.state_dict().items() if not k.startswith("blocks.")}
    missing, unexpected = grown.load_state_dict(outside, strict=False)
    assert not unexpected and all(k.startswith("blocks.") for k in missing), (missing, unexpected)
    stack: list[nn.Module] = []
    extra = layers - old
    for i, layer in enumerate(model.blocks.layers):
        stack.append(copy.deepcopy(layer))
        while len(stack) - (i + 1) < (i + 1) * extra // old:  # new layers placed so far < their share by now
            stack.append(_identity_layer(grown.blocks.layers[len(stack)]))
    grown.blocks.layers = nn.ModuleList(stack)
    return grown.train(model.training)


def _identity_layer(layer: nn.TransformerEncoderLayer) -> nn.TransformerEncoderLayer:
    """``layer`` with fresh weights and zeroed residual branches (attention output projection, second feed-forward map).

    Fresh, because ``nn.TransformerEncoder`` builds its layers as copies of one: each new layer gets its own draw so
    that the new layers do not start correlated.
    """
    layer.self_attn._reset_parameters()
    layer.linear1.reset_parameters()
    for linear in (layer.self_attn.out_proj, layer.linear2):
        nn.init.zeros_(linear.weight)
        nn.init.zeros_(linear.bias)
    return layer
