"""The diagonal Gaussian posterior that the P-VAE encoder returns.

The encoder predicts, for every latent element, a mean and a log-variance; this object turns the pair into what a
training loop and an inference pipeline need: a reparameterized sample (training), the mode (inference, z = mu) and
the KL divergence to the standard normal prior (the regularizer of the loss).
"""

from __future__ import annotations

import torch


class DiagonalGaussian:
    """N(mean, exp(logvar)) with independent elements; ``mean`` and ``logvar`` share any shape [B, ...].

    ``logvar`` is clamped to ``logvar_range`` so that exp() neither overflows nor collapses to zero early in
    training (the range of Stable Diffusion's autoencoder, -30..20, is the default).
    """

    def __init__(
        self,
        mean: torch.Tensor,
        logvar: torch.Tensor,
        logvar_range: tuple[float, float] = (-30.0, 20.0),
    ) -> None:
        if mean.shape != logvar.shape:
            raise ValueError(f"mean {tuple(mean.shape)} and logvar {tuple(logvar.shape)} must have the same shape")
        self.mean = mean
        self.logvar = logvar.clamp(*logvar_range)
        self.std = torch.exp(0.5 * self.logvar)
        self.var = torch.exp(self.logvar)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """z = mean + std * eps, eps ~ N(0, I); differentiable in mean and logvar. Same shape as ``mean``."""
        eps = torch.randn(self.mean.shape, generator=generator, device=self.mean.device, dtype=self.mean.dtype)
        return self.mean + self.std * eps

    def mode(self) -> torch.Tensor:
        """The most likely value, the mean; used at inference."""
        return self.mean

    def kl(self) -> torch.Tensor:
        """KL(N(mean, var) || N(0, I)) summed over every non-batch dimension: shape [B].

        Summing over all of dims 1..n (not a fixed list of three) keeps the value right for 5-D latents
        [B, C, D, H, W].
        """
        per_element = 0.5 * (self.mean.pow(2) + self.var - 1.0 - self.logvar)
        return per_element.flatten(start_dim=1).sum(dim=1)
