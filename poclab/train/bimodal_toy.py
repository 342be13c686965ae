"""A toy problem with two modes, where a regression lands between them and the flow sampler draws both.

Eight tokens of four numbers on a 2 x 2 x 2 grid: the first four are given and are noise that says nothing about
the other four, which are all +a or all -a (a fair coin per example). The best regression of the unknown tokens is
their mean over the two modes, 0, which is neither; a sampler of the conditional distribution puts each draw at
+a or -a. It trains in seconds on a CPU: the tests hold the sampler to it, and the sampling notebook shows it.

Both toy models train in double precision. In single precision, the last bits that differ between the vector
kernels one processor or another picks (AVX2, AVX-512) grow with every Adam step, and enough of them change which
mode a few draws land in; in double precision the printed results are the same on every kernel.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from poclab.models.config import SLTConfig
from poclab.models.sampler import FlowSampler, flow_matching_loss, sample_noise
from poclab.models.slt import SLT, slt_loss

TOY_CONFIG = SLTConfig(token_dim=4, tiles_per_axis=2, width=32, heads=4, ff_dim=64, layers=2, dropout=0.0)
GIVEN = 4  # the first four tokens are given, the last four unknown


@contextmanager
def double_precision():
    """Every tensor and module made inside is float64 (torch's default dtype, restored on the way out); a
    context manager, or a decorator of a function that runs inside it."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def bimodal_batch(n: int, rng: np.random.Generator, mode: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(tokens [n, 8, 4], mask [n, 8]): given noise, then four unknown tokens all at +mode or all at -mode."""
    config = TOY_CONFIG
    tokens = rng.normal(0, 0.3, size=(n, config.n_tokens, config.token_dim))
    signs = rng.choice([-1.0, 1.0], size=n)
    tokens[:, GIVEN:] = signs[:, None, None] * mode
    mask = np.zeros((n, config.n_tokens), bool)
    mask[:, GIVEN:] = True
    return torch.from_numpy(tokens), torch.from_numpy(mask)


@dataclass(frozen=True)
class ToyModels:
    """The regression (an SLT trained with the paper's L1 loss) and the flow sampler started from it."""

    slt: SLT
    sampler: FlowSampler
    mode: float


@double_precision()
def train_toy_models(seed: int = 0, slt_steps: int = 300, sampler_steps: int = 600, mode: float = 1.0,
                     lr: float = 3e-3, batch: int = 64) -> ToyModels:
    """Train both toy models with Adam, seeded, in double precision; a few seconds on a CPU."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    slt = SLT(TOY_CONFIG)
    optimizer = torch.optim.Adam(slt.parameters(), lr=lr)
    for _ in range(slt_steps):
        tokens, mask = bimodal_batch(batch, rng, mode)
        loss, _ = slt_loss(slt(tokens, mask), tokens, mask)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    sampler = FlowSampler.from_slt(slt)
    sampler.noise_scale.fill_(mode)  # the RMS of the unknown tokens
    optimizer = torch.optim.Adam(sampler.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(sampler_steps):
        tokens, mask = bimodal_batch(batch, rng, mode)
        noise, t = torch.randn(tokens.shape, generator=generator), torch.rand(batch, generator=generator)
        loss, _ = flow_matching_loss(sampler, tokens, mask, noise, t, sampler.noise_scale)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return ToyModels(slt.eval(), sampler.eval(), mode)


@double_precision()
@torch.no_grad()
def toy_outputs(models: ToyModels, n: int = 64, seed: int = 1, mean_time: float = 0.0, steps: int = 8,
                temperature: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(regression [n], samples [n]): the mean of the four unknown tokens' numbers per example, for the SLT's
    prediction and for one draw of the sampler each, on ``n`` fresh examples. ``mean_time`` > 0 starts each draw
    from the SLT's prediction at that flow time, as sample 0 of :class:`~poclab.complete.sampling.SampledCompleter`
    starts (at its ``first_temperature``, pass ``temperature``; 1 draws what the sampler learned)."""
    tokens, mask = bimodal_batch(n, np.random.default_rng(seed), models.mode)
    predicted = models.slt(tokens, mask)
    noise = sample_noise(list(range(n)), tuple(tokens.shape[1:]))
    drawn = models.sampler.sample(tokens, mask, noise, steps, temperature, predicted, mean_time)
    return predicted[:, GIVEN:].mean(dim=(1, 2)).numpy(), drawn[:, GIVEN:].mean(dim=(1, 2)).numpy()
