"""A sampler of the unknown tokens: conditional flow matching in the P-VAE's latent space (not in the paper).

The SLT regresses one token per unknown tile: the mean of the completions that the given tiles allow. Where they
leave a part's place open, the mean of several plates is no plate, and the tile decodes to no surface. The
:class:`FlowSampler` draws one completion per sample instead, from the same latent space and for the same tokens.

Flow matching (Lipman et al. 2023; the straight paths of rectified flow, Liu et al. 2023) learns to carry noise to
data along straight lines: with x0 ~ N(0, s^2 I) (s = :attr:`FlowSampler.noise_scale`, the RMS of the training
tokens) and x1 the unknown tokens of a training shape, the state at time t in [0, 1] is
``x_t = (1 - t) x0 + t x1``. The network sees the given tokens, the state x_t at the unknown positions and t, and
predicts x1 (the "x-prediction" form); the velocity that moves x_t is ``(x1_hat - x_t) / (1 - t)``.
:meth:`FlowSampler.sample` integrates it with a few Euler steps; the last step lands on x1_hat itself.

The network is the SLT's (:mod:`poclab.models.slt`), with two additions that start at zero: a linear map of the
state into the unknown positions' embeddings, and an embedding of t. Built from a trained SLT
(:meth:`FlowSampler.from_slt`), the sampler therefore starts as that SLT, predicting its mean whatever the noise,
and training teaches it to commit. Mask = True means unknown, as everywhere in poclab.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from poclab.errors import ConfigError
from poclab.models.config import SLTConfig
from poclab.models.slt import SLT, TokenEmbedding, check_tokens_and_mask, transformer_stack

DEFAULT_STEPS = 8  # Euler steps of one sample (docs/performance.md measures the cost of each)


def time_encoding(t: torch.Tensor, width: int) -> torch.Tensor:
    """Sinusoidal features of flow times t [B] in [0, 1] -> [B, width] (the Transformer's frequencies, t * 1000)."""
    half = width // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, dtype=torch.float32) / half)  # [half]
    angles = 1000.0 * t.float()[:, None] * freqs[None]  # [B, half]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)  # [B, width]


class FlowSampler(nn.Module):
    """(tokens [B, T, D], mask [B, T] bool, state [B, T, D], t [B]) -> predicted clean tokens x1_hat [B, T, D].

    Only the unknown positions of ``state`` and of the output mean anything; ``tokens`` is read at the given ones.
    """

    def __init__(self, config: SLTConfig) -> None:
        super().__init__()
        self.config = config
        d, width = config.token_dim, config.width
        self.mask_token = nn.Parameter(torch.zeros(d))
        nn.init.normal_(self.mask_token, std=0.02)
        self.embed = TokenEmbedding(config)
        self.state_in = nn.Linear(d, width)
        self.time_mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        for zero in (self.state_in, self.time_mlp[2]):  # added terms that start at zero: the SLT's function
            nn.init.zeros_(zero.weight)
            nn.init.zeros_(zero.bias)
        self.blocks = transformer_stack(config)
        self.norm = nn.LayerNorm(config.width)
        self.up = nn.Linear(config.width, d)
        # the scale of the source noise, in token units; set from the training tokens (train_sampler) and saved
        self.register_buffer("noise_scale", torch.tensor(1.0))

    @classmethod
    def from_slt(cls, slt: SLT) -> "FlowSampler":
        """A sampler that computes ``slt``'s function (whatever state and time it is given) until it is trained."""
        sampler = cls(slt.config).to(slt.mask_token.dtype)  # the SLT's precision too
        missing, unexpected = sampler.load_state_dict(slt.state_dict(), strict=False)
        assert not unexpected, unexpected  # the SLT's every weight has a place here
        return sampler

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor, state: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        check_tokens_and_mask(tokens, mask, self.config)
        unknown = mask[..., None]  # [B, T, 1]
        x = torch.where(unknown, self.mask_token, tokens)  # [B, T, D]: as in the SLT, nothing of the truth leaks
        h = self.embed(x)  # [B, T, width]
        h = h + unknown * self.state_in(state / self.noise_scale)  # the state enters at the unknown positions only
        h = h + self.time_mlp(time_encoding(t, self.config.width).to(h.dtype))[:, None]  # [B, 1, width], every position
        return self.up(self.norm(self.blocks(h)))  # [B, T, D]

    @torch.no_grad()
    def sample(
        self, tokens: torch.Tensor, mask: torch.Tensor, noise: torch.Tensor, steps: int = DEFAULT_STEPS,
        temperature: float = 1.0, start: torch.Tensor | None = None, start_time: torch.Tensor | float = 0.0,
    ) -> torch.Tensor:
        """Tokens [B, T, D] with their unknown positions (``mask`` [B, T] True) drawn from ``noise`` [B, T, D].

        ``noise`` is standard normal (the caller draws it with a seeded generator; :func:`sample_noise`); it is
        scaled by :attr:`noise_scale` and by ``temperature`` here: below 1 the draws start closer to the middle of
        the source distribution, trading diversity for samples nearer the likeliest completions (as the
        temperature of a language model does). The given positions are returned as ``tokens`` has them.

        ``start`` [B, T, D] and ``start_time`` (a float or [B] in [0, 1)) start the flow part-way, as SDEdit
        (Meng et al. 2022) does: from ``x_t0 = (1 - t0) x0 + t0 start``, the point of the straight path from the
        noise x0 to ``start`` at time t0, and the ``steps`` Euler steps cover t0 to 1. A row with t0 = 0 is a draw
        from noise alone, whatever ``start`` holds there.
        """
        if steps < 1:
            raise ConfigError(f"a sample needs at least one flow step, got steps={steps}")
        if not temperature >= 0:
            raise ConfigError(f"the temperature must be >= 0, got {temperature}")
        b = tokens.shape[0]
        t0 = torch.as_tensor(start_time, dtype=torch.float32).expand(b)  # [B]
        if not bool(((t0 >= 0) & (t0 < 1)).all()):
            raise ConfigError(f"a flow starts at a time in [0, 1), got {start_time}")
        state = noise * self.noise_scale * temperature  # x0, [B, T, D]
        if start is not None:
            w = t0.to(state.dtype)[:, None, None]  # [B, 1, 1]
            state = (1 - w) * state + w * start.to(state.dtype)  # x_t0
        for i in range(steps):
            t = t0 + (1 - t0) * (i / steps)  # [B]
            x1_hat = self(tokens, mask, state, t)  # [B, T, D]
            state = x1_hat if i == steps - 1 else state + (x1_hat - state) / (steps - i)  # dt / (1 - t)
        return torch.where(mask[..., None], state, tokens)


def sample_noise(seeds: list[int], shape: tuple[int, int]) -> torch.Tensor:
    """Standard-normal noise [len(seeds), T, D], row k from a generator seeded by ``seeds[k]`` alone, so that a
    sample does not depend on how many others are drawn beside it."""
    rows = [torch.randn(shape, generator=torch.Generator().manual_seed(int(seed))) for seed in seeds]
    return torch.stack(rows)


def flow_matching_loss(
    model: nn.Module, tokens: torch.Tensor, mask: torch.Tensor, noise: torch.Tensor, t: torch.Tensor,
    scale: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean squared error of x1_hat at the unknown tokens, in noise-scale units; -> (loss, x1_hat [B, T, D]).

    ``model`` is a :class:`FlowSampler` (or its DistributedDataParallel wrapper) and ``scale`` its
    :attr:`~FlowSampler.noise_scale`. tokens [B, T, D] (x1 at the unknown positions, the condition at the given
    ones); mask [B, T] (True = unknown; an example without an unknown token adds nothing); noise [B, T, D]
    standard normal; t [B] in [0, 1].
    """
    x1 = tokens
    state = (1 - t)[:, None, None] * noise * scale + t[:, None, None] * x1  # x_t, [B, T, D]
    x1_hat = model(tokens, mask, state, t)  # [B, T, D]
    per_token = ((x1_hat - x1) / scale).square().mean(dim=-1)  # [B, T]
    weight = mask.to(per_token.dtype)
    loss = (per_token * weight).sum() / weight.sum().clamp_min(1)
    return loss, x1_hat
