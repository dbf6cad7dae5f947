"""A GPT-2 style causal transformer (pre-norm, learned positions) over *context tokens followed by
query tokens*.

Context tokens attend causally to earlier context tokens. Each query token attends to the context
steps its row of ``visible`` allows, and to itself, never to other queries. So one forward pass scores
many query states against one context (DESIGN.md, performance notes), and queries that see a prefix
reproduce DPT's "predict at every context prefix" training.

The pass runs in two parts, context then queries (docs/architecture.md, *The transformer's two
passes*): the context's causal self-attention, then each query against the context's keys and values
and its own. That is the joint pass over ``attention_mask(visible)`` without the work its mask throws
away (the query x query block, zero but its diagonal, and the last layer's context outputs, which
nothing reads); ``tests/test_models.py`` holds the two equal in outputs and gradients.
"""

from __future__ import annotations

import math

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
        outputs: bool = True,
    ) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """Self-attention of ``x`` (the context) under ``mask``: the block's output (None where
        ``outputs`` is False: only the keys and values are wanted) and its keys and values
        ``(B, n_head, T, E / n_head)``."""
        q, k, v = self._heads(x)
        if not outputs:
            return None, k, v
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, is_causal=is_causal, dropout_p=self.dropout if self.training else 0.0
        )
        return self._finish(x, y), k, v

    def forward_queries(
        self, x: torch.Tensor, k_ctx: torch.Tensor, v_ctx: torch.Tensor, sees: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Query tokens ``(B, Q, E)`` against the context's keys and values ``(B, n_head, C, E / n_head)``
        and their own: each sees the context steps ``sees`` allows (bool, broadcast to ``(B, 1, Q, C)``;
        None: all of them) and itself, no other query. A query that sees no step attends to itself."""
        q, k, v = self._heads(x)
        c = k_ctx.shape[2]
        scale = 1.0 / math.sqrt(q.shape[-1])
        to_ctx = torch.matmul(q, k_ctx.transpose(-1, -2)) * scale  # (B, h, Q, C)
        if sees is not None:
            to_ctx = to_ctx.masked_fill(~sees, float("-inf"))
        to_self = (q * k).sum(-1, keepdim=True) * scale  # (B, h, Q, 1)
        p = torch.softmax(torch.cat([to_ctx, to_self], -1), -1)
        if self.training and self.dropout:
            p = F.dropout(p, self.dropout)
        y = torch.matmul(p[..., :c].to(v_ctx.dtype), v_ctx) + p[..., c:] * v
        return self._finish(x, y)


def query_sees(visible: torch.Tensor | None, keep: torch.Tensor | None) -> torch.Tensor | None:
    """The context steps each query attends to, for :meth:`Block.forward_queries`: ``visible`` ``(Q, C)``
    narrowed to the kept steps ``keep`` ``(B, C)``; None when both are None or ``visible`` is all True
    and nothing is dropped (no mask at all)."""
    if visible is not None and bool(visible.all()):
        visible = None
    if keep is None:
        return visible
    kept = keep[:, None, None, :]  # (B, 1, 1, C)
    return kept if visible is None else kept & visible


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
        return self._query_pass(self._context_pass(context, keep), query, query_sees(visible, keep))

    def _context_pass(
        self, context: torch.Tensor, keep: torch.Tensor | None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-layer keys and values of the context (causal; steps ``keep`` drops seen by none but
        themselves). The last layer stops at its keys and values: no query reads its context outputs."""
        c = context.shape[1]
        x = self.drop(self.ctx_in(context) + self.pos(torch.arange(c, device=context.device)))  # (B, C, E)
        mask = None
        if keep is not None:
            mask = with_keep(torch.ones(c, c, dtype=torch.bool, device=context.device).tril(), keep, c)
        kv = []
        for i, blk in enumerate(self.blocks):
            out, k, v = blk(x, mask, is_causal=keep is None, outputs=i < len(self.blocks) - 1)
            kv.append((k, v))
            if out is not None:
                x = out
        return kv

    def _query_pass(
        self, kv: list[tuple[torch.Tensor, torch.Tensor]], query: torch.Tensor, sees: torch.Tensor | None
    ) -> torch.Tensor:
        x = self.drop(self.query_in(query) + self.pos.weight[self.max_context])  # (B, Q, E)
        for blk, (k, v) in zip(self.blocks, kv, strict=True):
            x = blk.forward_queries(x, k, v, sees)
        return self.ln_f(x)  # (B, Q, E)

    @torch.no_grad()
    def encode_context(
        self, context: torch.Tensor, keep: torch.Tensor | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-layer keys and values of the context. Context tokens never attend to queries, so this
        cache is exact: deployment encodes a context once and then scores one query per step."""
        return self._context_pass(context, keep)

    @torch.no_grad()
    def query_cached(
        self, cache: list[tuple[torch.Tensor, torch.Tensor]], query: torch.Tensor, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Hidden states ``(B, Q, E)`` of queries that see the whole cached context (its kept steps)."""
        return self._query_pass(cache, query, query_sees(None, keep))


def _init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, std=0.02)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, std=0.02)
