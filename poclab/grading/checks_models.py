"""Checkers of notebooks ex03 and ex04 (part 1): the SLT's input and loss, and one AutoDecoder step.

They compare with :func:`poclab.models.positional.sinusoidal_encoding_3d`, the first step of
:meth:`poclab.models.slt.SLT.forward` (masked tokens replaced by the mask token), :func:`poclab.models.slt.slt_loss`
(the paper's Eqs. 1 and 2) and the loss of :func:`poclab.complete.refine.refine_codes` on a small random P-VAE
(8^3 tiles, 4 latent channels), so every check takes milliseconds. Torch is imported here only.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch

from poclab.geometry.tiles import tile_coords
from poclab.grading.result import close, diagnose, fail, need_callable, need_shape, to_float, to_numpy
from poclab.models.config import PVAEConfig
from poclab.models.positional import sinusoidal_encoding_3d
from poclab.models.pvae import PVAE
from poclab.models.slt import slt_loss as library_slt_loss


def _encoding(coords: np.ndarray, channels: int, *, cos_first=False, interleave=False, exponent=2.0,
              total=False, axes=(0, 1, 2), cut=True) -> np.ndarray:
    """The 3D encoding with one typical change switched on (all off: poclab's encoding)."""
    c = 2 * math.ceil(channels / 6)
    w = 10000.0 ** (-exponent * np.arange(c // 2) / (channels if total else c))
    blocks = []
    for axis in axes:
        angles = coords[:, axis, None] * w
        pair = [np.cos(angles), np.sin(angles)] if cos_first else [np.sin(angles), np.cos(angles)]
        blocks.append(np.stack(pair, axis=2).reshape(len(coords), c) if interleave else np.concatenate(pair, 1))
    out = np.concatenate(blocks, axis=1)
    return out[:, :channels] if cut else out


def check_positional_encoding(positional_encoding) -> None:
    """``positional_encoding(coords, channels)``: coords [T, 3] -> [T, channels], per axis c = 2 ceil(channels/6)
    channels, sin(pos w_m) then cos(pos w_m), w_m = 10000^(-2m/c); blocks x, y, z concatenated and cut."""
    need_callable(positional_encoding, "positional_encoding")
    rng = np.random.default_rng(21)
    for coords, channels in ((tile_coords(4).astype(np.float64), 12), (tile_coords(4).astype(np.float64), 16),
                             (rng.uniform(0, 4, size=(10, 3)), 10)):
        what = f"positional_encoding(coords [{len(coords)}, 3], {channels})"
        got = to_numpy(positional_encoding(coords.copy(), channels), what)
        full = _encoding(coords, channels, cut=False)
        if got.shape == full.shape and full.shape[1] != channels:
            fail(f"your encoding has {full.shape[1]} channels; cut the concatenated blocks to the first "
                 f"{channels} (channels)")
        need_shape(got, (len(coords), channels), what, "one row of `channels` numbers per position")
        diagnose(got, sinusoidal_encoding_3d(coords, channels).numpy(), [
            (_encoding(coords, channels, cos_first=True), "each axis' block is sin first, then cos: "
                                                          "[sin(pos w_0..), cos(pos w_0..)]; yours starts with cos"),
            (_encoding(coords, channels, interleave=True), "you interleaved sin and cos (sin w_0, cos w_0, sin w_1, "
                                                           "...); poclab puts all sines of an axis first, then all "
                                                           "cosines"),
            (_encoding(coords, channels, exponent=1.0), "your frequencies fall too slowly: w_m = 10000^(-2m/c), "
                                                        "with the factor 2"),
            (_encoding(coords, channels, total=True), "you used the total channel count in the frequencies; use "
                                                      "the channels per axis c = 2 ceil(channels / 6)"),
            (_encoding(coords, channels, axes=(2, 1, 0)), "your blocks are in (z, y, x) order; x comes first"),
        ], what, rtol=1e-4, atol=1e-5)


def check_mask_tokens(mask_tokens) -> None:
    """``mask_tokens(tokens, mask, mask_token)``: tokens [B, T, D], mask [B, T] bool (True = unknown), mask_token
    [D] (a learned parameter) -> [B, T, D], every token under True replaced by the mask token."""
    need_callable(mask_tokens, "mask_tokens")
    generator = torch.Generator().manual_seed(22)
    tokens = torch.randn(2, 8, 6, generator=generator)
    mask = torch.rand(2, 8, generator=generator) < 0.5
    mask[0, 0], mask[0, 1] = True, False
    mask_token = torch.nn.Parameter(torch.randn(6, generator=generator))
    given = tokens.clone()
    out = mask_tokens(given, mask.clone(), mask_token)
    got = to_numpy(out, "mask_tokens(tokens, mask, mask_token)")
    need_shape(got, tuple(tokens.shape), "mask_tokens(tokens, mask, mask_token)", "the tokens keep their shape")
    m = mask[..., None]
    with torch.no_grad():
        diagnose(got, torch.where(m, mask_token, tokens).numpy(), [
            (torch.where(~m, mask_token, tokens).numpy(), "you replaced the given tokens; True means unknown: the "
                                                          "tokens under True become the mask token"),
            (torch.where(m, 0.0, tokens).numpy(), "masked tokens become the learned mask token, not zeros"),
            (tokens.numpy(), "your tokens came back unchanged: every token under True becomes mask_token"),
            (torch.where(m, tokens + mask_token, tokens).numpy(), "you added the mask token to the masked tokens; "
                                                                  "replace them, or their content leaks into the "
                                                                  "SLT's answer"),
        ], "mask_tokens(tokens, mask, mask_token)")
    if not torch.equal(given, tokens):
        fail("you changed the tokens passed in (in place); build a new tensor, e.g. with torch.where")
    if not torch.is_tensor(out) or not out.requires_grad:
        fail("the result does not carry gradients to mask_token, a learned parameter: return a torch tensor "
             "built from mask_token itself (no .detach(), .data, .item() or numpy)")
    out.sum().backward()
    if mask_token.grad is None or not torch.allclose(mask_token.grad, mask.sum().float().expand(6)):
        fail("the gradient of mask_token is not one per masked token: every masked position must use mask_token")


def _loss_variants(pred, target, mask):
    """poclab's alpha/beta loss and its typical wrong versions, each [B] per example before the batch mean."""
    n = mask.shape[1]
    w = mask.double()
    masked, known = w.sum(1), n - w.sum(1)

    def terms(per_token):
        return ((per_token * w).sum(1) / masked.clamp_min(1), (per_token * (1 - w)).sum(1) / known.clamp_min(1))

    l1m, l1k = terms((pred - target).abs().mean(-1))
    l2m, l2k = terms(((pred - target) ** 2).mean(-1))
    sm, sk = terms((pred - target).abs().sum(-1))
    alpha, beta = masked / n, known / n
    return {
        "swapped": (beta * l1m + alpha * l1k).mean(), "unweighted": (l1m + l1k).mean(),
        "squared": (alpha * l2m + beta * l2k).mean(), "sum_d": (alpha * sm + beta * sk).mean(),
        "batch_sum": (alpha * l1m + beta * l1k).sum(),
    }


def check_slt_loss(slt_loss) -> None:
    """``slt_loss(pred, target, mask)``: pred, target [B, T, D], mask [B, T] bool (True = masked) -> a scalar
    tensor, alpha * L1_masked + beta * L1_given per example with alpha = M/N, beta = (N-M)/N, averaged."""
    need_callable(slt_loss, "slt_loss")
    generator = torch.Generator().manual_seed(23)
    pred = torch.randn(4, 8, 3, generator=generator, dtype=torch.float64)
    target = torch.randn(4, 8, 3, generator=generator, dtype=torch.float64)
    mask = torch.zeros(4, 8, dtype=torch.bool)
    mask[0, :3] = True  # M = 3
    mask[2] = True  # M = N: no given token
    mask[3, 2:7] = True  # M = 5; example 1 has M = 0: no masked token
    x = pred.clone().requires_grad_(True)
    out = slt_loss(x, target.clone(), mask.clone())
    got = to_float(out, "slt_loss(pred, target, mask)")
    if np.isnan(got):
        fail("your loss is NaN when an example has no masked token (M = 0) or no given one (M = N): a term whose "
             "token set is empty contributes 0 (divide by max(M, 1))")
    expected = library_slt_loss(pred, target, mask)[0].item()
    wrong = _loss_variants(pred, target, mask)
    diagnose(got, expected, [
        (wrong["swapped"].item(), "alpha and beta are swapped: alpha = M/N weighs the masked term, beta = (N-M)/N "
                                  "the given one (Eqs. 1-2)"),
        (wrong["unweighted"].item(), "you added the two terms without the weights alpha = M/N and beta = (N-M)/N"),
        (wrong["squared"].item(), "the terms are L1 errors (mean absolute difference), not squared ones"),
        (wrong["sum_d"].item(), "average over the D numbers of each token too (a mean absolute error), not their "
                                "sum"),
        (wrong["batch_sum"].item(), "you summed the examples' losses; average them over the batch"),
    ], "slt_loss(pred, target, mask)")
    if not torch.is_tensor(out) or out.grad_fn is None:
        fail("your loss carries no gradient back to pred (.item(), numpy or .detach() inside?); return the torch "
             "tensor, so that training can call loss.backward()")


def _small_pvae() -> PVAE:
    """A random P-VAE on 8^3 tiles (clamp 0.5), the same weights every call, in training mode as built; float64,
    so that a step of 1e-5 next to codes of 1 is still exact to many digits."""
    with torch.random.fork_rng():
        torch.manual_seed(24)
        return PVAE(PVAEConfig(tile_size=8, encoder_channels=(4, 8, 8), latent_channels=4, decoder_channels=(8, 4),
                               blocks_per_stage=1, clamp=0.5)).double()


def _ad_step(pvae, codes, target, lr, *, clip=True, square=False, mean=False, train=False):
    """One gradient-descent step of the AutoDecoder loss, on a copy of ``pvae``: -> (step, loss at the start)."""
    model = copy.deepcopy(pvae).train(train)
    c = codes.clone().requires_grad_(True)
    goal = model.clip(target) if clip else target
    error = model.decode(c) - goal
    per_tile = (error**2 if square else error.abs()).flatten(start_dim=1).mean(dim=1)  # [T]
    loss = per_tile.mean() if mean else per_tile.sum()
    (grad,) = torch.autograd.grad(loss, c)
    return -lr * grad, loss.item()


def check_autodecoder_step(autodecoder_step) -> None:
    """``autodecoder_step(pvae, codes, target, lr)`` -> (new_codes, loss): one gradient-descent step on codes
    [T, C, 2, 2, 2] of loss = sum over tiles of mean |decode(codes) - clip(target)|, the P-VAE frozen (eval
    mode, weights unchanged); target [T, 1, p, p, p]; loss at the codes given."""
    need_callable(autodecoder_step, "autodecoder_step")
    pvae = _small_pvae()
    generator = torch.Generator().manual_seed(25)
    codes = torch.randn(5, 4, 2, 2, 2, generator=generator, dtype=torch.float64)
    target = torch.rand(5, 1, 8, 8, 8, generator=generator, dtype=torch.float64) * 3.0 - 1.5  # beyond the clamp
    lr = 0.5
    weights = {k: v.clone() for k, v in pvae.named_parameters()}
    buffers = {k: v.clone() for k, v in pvae.named_buffers()}
    given = codes.clone()
    answer = autodecoder_step(pvae, given, target.clone(), lr)
    if not isinstance(answer, (tuple, list)) or len(answer) != 2:
        fail("return two things: (new_codes, loss)")
    new = to_numpy(answer[0], "new_codes")
    need_shape(new, tuple(codes.shape), "new_codes", "one code [C, 2, 2, 2] per tile, like codes")
    step, loss = _ad_step(pvae, codes, target, lr)
    grad = -step / lr
    grad_sign = grad / (grad.abs() + 1e-8)  # Adam's first step, bias-corrected: lr * g / (|g| + eps)
    scale = float(np.abs(step.numpy()).max())
    got_step = new - codes.numpy()
    diagnose(got_step, step.numpy(), [
        (-step.numpy(), "your step goes uphill: subtract lr x gradient (codes - lr * grad)"),
        (_ad_step(pvae, codes, target, lr, mean=True)[0].numpy(),
         "your loss averages the tiles' errors; sum them (each tile its own mean error), as refine_codes does, so "
         "that each code gets its own tile's gradient: your step is T times too small"),
        (_ad_step(pvae, codes, target, lr, square=True)[0].numpy(),
         "the AutoDecoder loss is an L1 error (mean |decode(codes) - target|), not a squared one"),
        (_ad_step(pvae, codes, target, lr, train=True)[0].numpy(),
         "the decoder ran in training mode, so BatchNorm used this batch's statistics: call pvae.eval() first "
         "(refinement never trains the P-VAE)"),
        ((-lr * grad_sign).numpy(), "that is the first step of Adam, which moves every number by about lr; "
                                    "take one plain gradient-descent step here, codes - lr * grad"),
        (np.zeros_like(new), "your codes did not move: compute the gradient of the loss with respect to the codes "
                             "and take the step"),
    ], "your step (new_codes - codes)", rtol=1e-6, atol=1e-6 * scale)
    if any(not torch.equal(v, weights[k]) for k, v in pvae.named_parameters()):
        fail("the P-VAE's weights changed: only the codes are optimized; the decoder is frozen (take the "
             "gradient with respect to the codes only)")
    if any(not torch.equal(v, buffers[k]) for k, v in pvae.named_buffers()):
        fail("BatchNorm's running statistics changed, so the decoder ran in training mode: call pvae.eval() first")
    if not torch.equal(given, codes):
        fail("you changed the codes passed in (in place); return new codes and leave the input alone")
    got_loss = to_float(answer[1], "loss")
    if not close(got_loss, loss, rtol=1e-6):
        # The L1 gradient only sees the sign of the error, which clipping rarely changes: the loss tells.
        if close(got_loss, _ad_step(pvae, codes, target, lr, clip=False)[1], rtol=1e-6):
            fail("clip the target with pvae.clip(target) first, as the P-VAE was trained: beyond the clamp its "
                 "decoded values carry only the sign")
        if close(got_loss, _ad_step(pvae, codes + step, target, lr)[1], rtol=1e-6):
            fail("return the loss at the codes you were given (before the step), not after it")
        fail(f"your loss is {got_loss:.4g} where the sum over tiles of their mean L1 error is {loss:.4g}")
