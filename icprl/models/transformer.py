"""A GPT-2 style causal transformer (pre-norm, learned positions, ``scaled_dot_product_attention``)
over *context tokens followed by query tokens*, with an explicit attention mask.

Context tokens attend causally to earlier context tokens. Each query token attends to the context
steps its row of ``visible`` allows, and to itself, never to other queries. So one forward pass scores
many query states against one context (DESIGN.md, performance notes), and queries that see a prefix
reproduce DPT's "predict at every context prefix" training.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from icprl.config import ModelConfig


def attention_mask(visible: torch.Tensor) -> torch.Tensor:
    """Boolean mask ``(C + Q, C + Q)`` (True = may attend) from ``visible`` ``(Q, C)`` bool."""
    q, c = visible.shape
    dev = visible.device
    mask = torch.zeros(c + q, c + q, dtype=torch.bool, device=dev)
    mask[:c, :c] = torch.ones(c, c, dtype=torch.bool, device=dev).tril()  # causal context
    mask[c:, :c] = visible
    mask[c:, c:] = torch.eye(q, dtype=torch.bool, device=dev)  # each query sees itself only
    return mask


def with_keep(mask: torch.Tensor, keep: torch.Tensor | None, n_context: int) -> torch.Tensor:
    """``mask`` ``(L, C + X)`` narrowed to the kept context steps of each row: ``(B, 1, L, C + X)`` (heads
    broadcast), or ``mask`` itself where ``keep`` (``(B, C)`` bool) is None. A step left out (a pair the
    teacher skipped) is attended by no token; its own token attends to itself, so no row is empty."""
    if keep is None:
        return mask
    b, c = keep.shape
    if c != n_context:
        raise ValueError(f"keep mask {tuple(keep.shape)} must be (batch, context) with context {n_context}")
    rows, cols = mask.shape
    keys = torch.ones(b, cols, dtype=torch.bool, device=mask.device)
    keys[:, :c] = keep
    out = mask[None] & keys[:, None, :]  # (B, L, C + X)
    diag = torch.zeros(rows, cols, dtype=torch.bool, device=mask.device)  # each token sees itself
    r = torch.arange(rows, device=mask.device)
    diag[r, r + cols - rows] = True
    return (out | diag[None])[:, None]  # (B, 1, L, C + X)


def prefix_visible(n_queries: int, n_context: int, device: torch.device | None = None) -> torch.Tensor:
    """Query k (of ``n_queries``) sees the first ``round(k * C / (Q - 1))`` context steps: every prefix
    length 0..C when ``Q = C + 1``."""
    lens = torch.linspace(0, n_context, n_queries, device=device).round().long()  # (Q,)
    return torch.arange(n_context, device=device)[None, :] < lens[:, None]  # (Q, C)


def full_visible(n_queries: int, n_context: int, device: torch.device | None = None) -> torch.Tensor:
    return torch.ones(n_queries, n_context, dtype=torch.bool, device=device)


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.n_embd % cfg.n_head:
            raise ValueError(f"n_embd ({cfg.n_embd}) must be divisible by n_head ({cfg.n_head})")
        self.n_head, self.dropout = cfg.n_head, cfg.dropout
        self.ln1 = nn.LayerNorm(cfg.n_embd)
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.ln2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.n_embd, 4 * cfg.n_embd),
            nn.GELU(),
            nn.Linear(4 * cfg.n_embd, cfg.n_embd),
            nn.Dropout(cfg.dropout),
        )

    def _heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, t, e = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(e, dim=-1)  # each (B, T, E)
        # (B, T, E) -> (B, n_head, T, E / n_head)
        return tuple(z.view(b, t, self.n_head, e // self.n_head).transpose(1, 2) for z in (q, k, v))  # type: ignore[return-value]

    def _finish(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        b, _, t, _ = y.shape
        y = y.transpose(1, 2).reshape(b, t, x.shape[-1])  # (B, T, E)
        x = x + self.proj(y)
        return x + self.mlp(self.ln2(x))

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor | None,
        is_causal: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns the block's output and its keys and values ``(B, n_head, T, E / n_head)``."""
        q, k, v = self._heads(x)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, is_causal=is_causal, dropout_p=self.dropout if self.training else 0.0
        )
        return self._finish(x, y), k, v

    def forward_queries(
        self, x: torch.Tensor, k_ctx: torch.Tensor, v_ctx: torch.Tensor, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Query tokens ``(B, Q, E)`` against cached context keys/values; each sees all context (its kept
        steps, ``keep`` ``(B, C)``) and itself."""
        q, k, v = self._heads(x)
        n_q, c = x.shape[1], k_ctx.shape[2]
        mask = torch.cat(
            [torch.ones(n_q, c, dtype=torch.bool, device=x.device), torch.eye(n_q, dtype=torch.bool, device=x.device)],
            dim=1,
        )  # (Q, C + Q)
        mask = with_keep(mask, keep, c)
        y = F.scaled_dot_product_attention(q, torch.cat([k_ctx, k], 2), torch.cat([v_ctx, v], 2), attn_mask=mask)
        return self._finish(x, y)


class ContextQueryTransformer(nn.Module):
    """Embeds context tokens ``(B, C, Dc)`` and query tokens ``(B, Q, Dq)`` and returns the query
    positions' hidden states ``(B, Q, n_embd)``."""

    def __init__(self, cfg: ModelConfig, context_dim: int, query_dim: int, max_context: int):
        super().__init__()
        self.max_context = max_context
        self.ctx_in = nn.Linear(context_dim, cfg.n_embd)
        self.query_in = nn.Linear(query_dim, cfg.n_embd)
        self.pos = nn.Embedding(max_context + 1, cfg.n_embd)  # last index: the query position
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks: list[Block] = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))  # type: ignore[assignment]
        self.ln_f = nn.LayerNorm(cfg.n_embd)
        self.apply(_init)

    def forward(
        self, context: torch.Tensor, query: torch.Tensor, visible: torch.Tensor, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        b, c, _ = context.shape
        q = query.shape[1]
        if c > self.max_context:
            raise ValueError(f"context of {c} steps exceeds the model's max_context {self.max_context}")
        if visible.shape != (q, c):
            raise ValueError(f"visible mask {tuple(visible.shape)} must be (queries, context) = {(q, c)}")
        pos_c = self.pos(torch.arange(c, device=context.device))  # (C, E)
        pos_q = self.pos.weight[self.max_context]  # (E,)
        x = torch.cat([self.ctx_in(context) + pos_c, self.query_in(query) + pos_q], dim=1)  # (B, C+Q, E)
        x = self.drop(x)
        mask = with_keep(attention_mask(visible), keep, c)
        for blk in self.blocks:
            x = blk(x, mask)[0]
        return self.ln_f(x[:, c:])  # (B, Q, E)

    @torch.no_grad()
    def encode_context(
        self, context: torch.Tensor, keep: torch.Tensor | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-layer keys and values of the context. Context tokens never attend to queries, so this
        cache is exact: deployment encodes a context once and then scores one query per step."""
        c = context.shape[1]
        x = self.ctx_in(context) + self.pos(torch.arange(c, device=context.device))  # (B, C, E)
        causal = torch.ones(c, c, dtype=torch.bool, device=context.device).tril()
        mask = None if keep is None else with_keep(causal, keep, c)
        cache = []
        for blk in self.blocks:
            x, k, v = blk(x, mask, is_causal=keep is None)
            cache.append((k, v))
        return cache

    @torch.no_grad()
    def query_cached(
        self, cache: list[tuple[torch.Tensor, torch.Tensor]], query: torch.Tensor, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Hidden states ``(B, Q, E)`` of queries that see the whole cached context (its kept steps)."""
        x = self.query_in(query) + self.pos.weight[self.max_context]  # (B, Q, E)
        for blk, (k, v) in zip(self.blocks, cache, strict=True):
            x = blk.forward_queries(x, k, v, keep)
        return self.ln_f(x)


def _init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, std=0.02)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, std=0.02)
