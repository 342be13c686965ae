"""The SDF-Latent-Transformer: completes a grid of tile tokens in one forward pass (a masked autoencoder).

Pipeline of :meth:`SLT.forward` (paper section 3.2, Figure 3; SPEC section 6):

1. tokens at masked positions (mask = True = unknown) are replaced by one trainable mask token, before anything
   else touches them, so the content under the mask cannot leak into the output;
2. a linear map of each token (D -> D) is concatenated with the fixed 3D sinusoidal encoding of its tile
   coordinates (D channels) and mapped down to the model width (2D -> width);
3. a standard TransformerEncoder (pre-LayerNorm, see :class:`SLTConfig`) and a final LayerNorm;
4. a linear map back to token size (width -> D) predicts every token, masked or not.

Not the paper's: with ``config.retrieval_hint`` the SLT also takes a *hint*, the tokens of the training shape
whose given tiles are nearest to the query's (the retrieval baseline's pick, :mod:`poclab.pipelines.retrieval_hint`),
at every tile position. Two linear maps of the hint (D -> width, one for the given tiles and one for the unknown
ones; :class:`HintEmbedding`), zero-initialised so that a plain SLT's weights start the same function, are added to
the embedded tokens before the encoder. The hint at the given tiles tells the model how well the retrieved shape
fits the query; at the unknown ones, what it would paste in. Training decides how far to follow it: the L1
regression alone averages over every shape the given tiles allow, which leaves out parts where they say little (an
octant of a lamp), while a retrieved shape is one whole shape. (Measured in the model card: the hint rescues the
worst Oct completions but costs F1; no shipped SLT has it.)

Tokens are the flattened P-VAE posterior means, [C, 2, 2, 2] -> C * 8 numbers, in the row-major [x, y, z] tile
order of :func:`poclab.geometry.tiles.tile_coords`.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import torch
from torch import nn

from poclab.errors import ConfigError, MaskError
from poclab.geometry.tiles import tile_coords
from poclab.models.config import SLTConfig
from poclab.models.positional import sinusoidal_encoding_3d


class TokenEmbedding(nn.Module):
    """Token map concatenated with the 3D positional encoding, mapped to the width: [B, T, D] -> [B, T, width].

    Shared by the SLT and the autoregressive baseline so that both see their input the same way.
    """

    def __init__(self, config: SLTConfig) -> None:
        super().__init__()
        d = config.token_dim
        self.token = nn.Linear(d, d)
        # fixed, not learned, and rebuilt from the config: no need to store it in checkpoints
        self.register_buffer(
            "position", sinusoidal_encoding_3d(tile_coords(config.tiles_per_axis), d), persistent=False
        )  # [T, D]
        self.down = nn.Linear(2 * d, config.width)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, t, _ = tokens.shape
        position = self.position[:t].expand(b, t, -1)  # [B, T, D]
        return self.down(torch.cat([self.token(tokens), position], dim=-1))  # [B, T, width]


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


def transformer_stack(config: SLTConfig) -> nn.TransformerEncoder:
    """``config.layers`` standard encoder layers (batch first) of the configured width, heads and feed-forward size."""
    layer = nn.TransformerEncoderLayer(
        d_model=config.width,
        nhead=config.heads,
        dim_feedforward=config.ff_dim,
        dropout=config.dropout,
        batch_first=True,
        norm_first=config.norm_first,
    )
    # nested tensors only help with padding masks, which tile grids never have
    return nn.TransformerEncoder(layer, config.layers, enable_nested_tensor=False)


class HintEmbedding(nn.Module):
    """The retrieval hint's input: hint [B, T, D] and mask [B, T] (True = unknown) -> [B, T, width].

    One linear map for the given tiles and one for the unknown tiles, both zero-initialised (the SLT's function is
    then the plain one's). An example whose hint is all zeros has no hint and gets zeros, not the maps' biases.
    """

    def __init__(self, config: SLTConfig) -> None:
        super().__init__()
        self.given = nn.Linear(config.token_dim, config.width)
        self.unknown = nn.Linear(config.token_dim, config.width)
        for linear in (self.given, self.unknown):
            nn.init.zeros_(linear.weight)
            nn.init.zeros_(linear.bias)

    def forward(self, hint: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        present = hint.flatten(1).ne(0).any(dim=1).to(hint.dtype)[:, None, None]  # [B, 1, 1]
        embedded = torch.where(mask[..., None], self.unknown(hint), self.given(hint))  # [B, T, width]
        return embedded * present


class SLT(nn.Module):
    """SDF-Latent-Transformer: (tokens [B, T, D], mask [B, T] bool, True = unknown) -> predicted tokens [B, T, D]."""

    def __init__(self, config: SLTConfig) -> None:
        super().__init__()
        self.config = config
        self.mask_token = nn.Parameter(torch.zeros(config.token_dim))
        nn.init.normal_(self.mask_token, std=0.02)
        self.embed = TokenEmbedding(config)
        self.blocks = transformer_stack(config)
        self.norm = nn.LayerNorm(config.width)
        self.up = nn.Linear(config.width, config.token_dim)
        # zero-initialised: an --init SLT keeps its function
        self.hint = HintEmbedding(config) if config.retrieval_hint else None

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor, hint: torch.Tensor | None = None) -> torch.Tensor:
        """``hint`` [B, T, D] (only for an SLT with ``config.retrieval_hint``; None: no hint, which such an SLT is
        trained to take too) is the retrieved shape's tokens; rows of all zeros also mean "no hint"."""
        check_tokens_and_mask(tokens, mask, self.config)
        x = torch.where(mask[..., None], self.mask_token, tokens)  # [B, T, D]; masked content is gone from here on
        x = self.embed(x)  # [B, T, width]
        if hint is not None:
            x = x + self.embed_hint(hint, mask)  # [B, T, width]
        x = self.norm(self.blocks(x))  # [B, T, width]
        return self.up(x)  # [B, T, D]

    def embed_hint(self, hint: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """[B, T, D] hint under mask [B, T] -> [B, T, width] (:class:`HintEmbedding`)."""
        if self.hint is None:
            raise MaskError("this SLT takes no retrieval hint (its config has retrieval_hint=False); pass hint=None")
        if not isinstance(hint, torch.Tensor):
            raise MaskError(f"the hint must be a torch.Tensor like the tokens, got {type(hint).__name__}")
        weight = self.hint.given.weight
        if (hint.dtype, hint.device) != (weight.dtype, weight.device):
            raise MaskError(f"the hint is {hint.dtype} on {hint.device} and this SLT {weight.dtype} on "
                            f"{weight.device}; pass the hint as the tokens are, e.g. hint.to(tokens)")
        expected = (*mask.shape, self.config.token_dim)
        if tuple(hint.shape) != expected:
            raise MaskError(f"the hint must have the tokens' shape {expected}, got {tuple(hint.shape)}")
        return self.hint(hint, mask)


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


def check_tokens_and_mask(tokens: torch.Tensor, mask: torch.Tensor, config: SLTConfig) -> None:
    """Raise MaskError unless tokens is [B, T, D] and mask a bool [B, T] for this configuration."""
    expected = (config.n_tokens, config.token_dim)
    if tokens.ndim != 3 or tuple(tokens.shape[1:]) != expected:
        raise MaskError(f"tokens must have shape [B, {expected[0]}, {expected[1]}], got {tuple(tokens.shape)}")
    if mask.dtype != torch.bool or tuple(mask.shape) != tuple(tokens.shape[:2]):
        raise MaskError(
            f"mask must be a bool tensor of shape {tuple(tokens.shape[:2])} (True = unknown), "
            f"got {mask.dtype} {tuple(mask.shape)}"
        )


def slt_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """alpha * L1_masked + beta * L1_nonmasked per example, averaged over the batch; -> (loss, logs).

    pred, target [B, T, D]; mask [B, T] bool (True = masked). With M masked tokens of N per example,
    alpha = M / N and beta = (N - M) / N, so every tile weighs the same whatever the mask; a term whose token set
    is empty (M = 0 or M = N) contributes zero. The L1 terms are means over their tokens and the D numbers.
    """
    n = mask.shape[1]
    per_token = (pred - target).abs().mean(dim=-1)  # [B, T]
    weight = mask.to(per_token.dtype)
    masked_count = weight.sum(dim=1)  # [B], M
    known_count = n - masked_count  # [B], N - M
    l1_masked = (per_token * weight).sum(dim=1) / masked_count.clamp_min(1)  # [B]
    l1_known = (per_token * (1 - weight)).sum(dim=1) / known_count.clamp_min(1)  # [B]
    per_example = (masked_count / n) * l1_masked + (known_count / n) * l1_known  # [B]
    loss = per_example.mean()
    # the logged terms average over the examples that have such tokens at all
    logs = {
        "loss": loss.item(),
        "l1_masked": (l1_masked.sum() / (masked_count > 0).sum().clamp_min(1)).item(),
        "l1_known": (l1_known.sum() / (known_count > 0).sum().clamp_min(1)).item(),
    }
    return loss, logs
