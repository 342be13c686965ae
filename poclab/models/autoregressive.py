"""An AutoSDF-style autoregressive baseline of the SLT's size, kept for timing single-pass vs token-by-token.

A causal decoder-only transformer over the same T tokens, width and depth as an :class:`SLTConfig`: the input at
position t is the previous token (a learned start token at t = 0) embedded together with the positional encoding of
tile t, and the output at t predicts token t. :meth:`generate` produces the tokens one by one, one full forward per
step over the sequence so far (no key/value cache, as a plain ``nn.TransformerEncoder`` offers none), so a shape
costs T forwards where the SLT needs one. AutoSDF predicts discrete codebook indices; this baseline regresses the
continuous tokens instead, which leaves the cost of a step unchanged. It is not trained by poclab.
"""

from __future__ import annotations

import torch
from torch import nn

from poclab.models.config import SLTConfig
from poclab.models.slt import TokenEmbedding, transformer_stack


class AutoregressiveTransformer(nn.Module):
    """Causal transformer: tokens [B, t, D] (teacher forcing) -> next-token predictions [B, t, D]."""

    def __init__(self, config: SLTConfig) -> None:
        super().__init__()
        self.config = config
        self.start_token = nn.Parameter(torch.zeros(config.token_dim))
        nn.init.normal_(self.start_token, std=0.02)
        self.embed = TokenEmbedding(config)
        self.blocks = transformer_stack(config)
        self.norm = nn.LayerNorm(config.width)
        self.up = nn.Linear(config.width, config.token_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, t, D] with t <= T; output [B, t, D] where row s predicts token s from tokens 0..s-1."""
        b, t, _ = tokens.shape
        start = self.start_token.expand(b, 1, -1)  # [B, 1, D]
        x = self.embed(torch.cat([start, tokens[:, : t - 1]], dim=1))  # [B, t, width]
        causal = nn.Transformer.generate_square_subsequent_mask(t, device=x.device, dtype=x.dtype)  # [t, t]
        x = self.norm(self.blocks(x, mask=causal, is_causal=True))  # [B, t, width]
        return self.up(x)  # [B, t, D]

    @torch.no_grad()
    def generate(self, n_tokens: int | None = None, batch_size: int = 1) -> torch.Tensor:
        """Generate ``n_tokens`` (default T) tokens, one forward per token: -> [batch_size, n_tokens, D]."""
        n = self.config.n_tokens if n_tokens is None else n_tokens
        device = self.start_token.device
        tokens = torch.empty(batch_size, 0, self.config.token_dim, device=device)
        for _ in range(n):
            # the prediction for the next position reads only the tokens generated so far
            query = torch.cat([tokens, tokens.new_zeros(batch_size, 1, self.config.token_dim)], dim=1)
            next_token = self(query)[:, -1:]  # [B, 1, D]
            tokens = torch.cat([tokens, next_token], dim=1)
        return tokens
