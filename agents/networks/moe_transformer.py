"""DiffuView's policy head: a transformer noise network over action tokens with a noise-conditioned mixture of
experts (MoDE-style) in every block.

Sequence: ``[noise-level token, a_1 ... a_Tp]`` (learned positions on the actions). Each block is
``RMSNorm -> causal self-attention`` (token i attends to tokens <= i; the noise token sits at 0, so every action
sees it), ``RMSNorm -> cross-attention`` to the (RMS-normalised) observation and language tokens, and
``RMSNorm -> MoE feed-forward``. The router of every block reads only the noise-level (timestep) embedding, so
*which* experts run depends only on t: each sample runs its top-k of E experts (default top-2 of 4) with gates
that sum to 1. A Switch-style load-balancing term is returned as ``aux["moe_balance"]`` (add it, weighted, as
``loss_moe_balance``).

Because routing depends only on t, the experts per DDIM step can be precomputed once per policy
(``precompute_routing(timesteps)``, or ``with net.cached_routing(timesteps): ...`` around a sampling loop); the
cached path gives the same output as the uncached one and skips the routers.

Written here rather than taken from a library: diffusers' transformers have no causal action attention, no
token-level cross-attention to arbitrary observation tokens with RMSNorm, and no timestep-routed experts.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class MoETransformerConfig:
    """Sizes; defaults follow the paper (8 blocks, width 768, chunk of 10 actions, 2 observation frames)."""

    action_dim: int
    obs_dim: int = 768
    lang_dim: int = 384
    horizon: int = 10
    n_obs_steps: int = 2
    width: int = 768
    depth: int = 8
    num_heads: int = 12
    num_experts: int = 4
    top_k: int = 2
    mlp_ratio: float = 4.0
    causal: bool = True
    dropout: float = 0.0

    @classmethod
    def quick(cls, action_dim: int, **overrides) -> MoETransformerConfig:
        """CPU preset: 4 blocks, width 128, 4 heads."""
        base = {"width": 128, "depth": 4, "num_heads": 4, "obs_dim": 128}
        base.update(overrides)
        return cls(action_dim=action_dim, **base)


def timestep_embedding(timesteps: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding ``[B, dim]`` of (possibly fractional) timesteps ``[B]``."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, device=timesteps.device, dtype=torch.float32) / half
    )
    args = timesteps.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


class RoutingCache:
    """Experts and gates per block for a set of timesteps: ``{t: (indices [depth, k], gates [depth, k])}``."""

    def __init__(self, table: dict[int, tuple[torch.Tensor, torch.Tensor]]):
        self.table = table

    def lookup(self, timesteps: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per block ``(indices [B, k], gates [B, k])`` for timesteps ``[B]``; ``KeyError`` for an unknown t."""
        keys = [int(t) for t in timesteps.tolist()]
        missing = sorted({k for k in keys if k not in self.table})
        if missing:
            raise KeyError(f"timesteps {missing} are not in the routing cache (cached: {sorted(self.table)})")
        idx = torch.stack([self.table[k][0] for k in keys], dim=1)  # [depth, B, k]
        gates = torch.stack([self.table[k][1] for k in keys], dim=1)
        return [(idx[d].to(timesteps.device), gates[d].to(timesteps.device)) for d in range(idx.shape[0])]


class NoiseRoutedMoE(nn.Module):
    """E two-layer MLP experts; the router reads the noise embedding ``[B, D]`` only, one routing per sample."""

    def __init__(self, width: int, num_experts: int, top_k: int, mlp_ratio: float, dropout: float):
        super().__init__()
        if not 1 <= top_k <= num_experts:
            raise ValueError(f"need 1 <= top_k <= num_experts, got top_k={top_k}, num_experts={num_experts}")
        hidden = int(width * mlp_ratio)
        self.num_experts, self.top_k = num_experts, top_k
        self.router = nn.Linear(width, num_experts)
        self.experts = nn.ModuleList(
            nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, width))
            for _ in range(num_experts)
        )

    def route(self, noise_emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(indices [B, k], gates [B, k] summing to 1, router probabilities [B, E])``."""
        logits = self.router(noise_emb)
        top, indices = logits.topk(self.top_k, dim=-1)
        return indices, torch.softmax(top, dim=-1), torch.softmax(logits, dim=-1)

    def balance_loss(self, indices: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
        """Switch-Transformer load balancing ``E * sum_e f_e * P_e`` (1 when perfectly balanced)."""
        counts = F.one_hot(indices, self.num_experts).flatten(0, 1).float().mean(0)  # f_e, sums to 1
        return self.num_experts * (counts * probs.mean(0)).sum()

    def forward(self, x: torch.Tensor, indices: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(x)
        for e, expert in enumerate(self.experts):
            weight = (gates * (indices == e)).sum(-1)  # [B]
            rows = (indices == e).any(-1).nonzero(as_tuple=True)[0]
            if rows.numel() == 0:
                continue
            if rows.numel() == x.shape[0]:
                out = out + weight[:, None, None] * expert(x)
            else:
                out = out.index_add(0, rows, weight[rows, None, None] * expert(x[rows]))
        return out


class _Block(nn.Module):
    def __init__(self, cfg: MoETransformerConfig):
        super().__init__()
        w = cfg.width
        self.norm_sa, self.norm_ca, self.norm_ctx, self.norm_ff = (nn.RMSNorm(w) for _ in range(4))
        self.self_attn = nn.MultiheadAttention(w, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(w, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.moe = NoiseRoutedMoE(w, cfg.num_experts, cfg.top_k, cfg.mlp_ratio, cfg.dropout)

    def forward(self, x, context, attn_mask, indices, gates):
        h = self.norm_sa(x)
        x = x + self.self_attn(h, h, h, attn_mask=attn_mask, need_weights=False)[0]
        ctx = self.norm_ctx(context)
        x = x + self.cross_attn(self.norm_ca(x), ctx, ctx, need_weights=False)[0]
        return x + self.moe(self.norm_ff(x), indices, gates)


class MoETransformerNoiseNet(nn.Module):
    """``forward(noisy_actions [B,Tp,A], timesteps [B], obs_tokens, lang_tokens) -> [B, Tp, A]`` (+ aux).

    ``obs_tokens``: ``[B, K, obs_dim]`` or ``[B, To, K, obs_dim]`` (a learned per-frame embedding is added for the
    4-D form; To <= n_obs_steps). ``lang_tokens``: ``[B, L, lang_dim]``, ``[B, lang_dim]`` or ``None``.
    ``return_aux=True`` returns ``(out, {"moe_balance": scalar, "expert_indices": [depth, B, k]})``; the last aux
    is also kept in ``self.last_aux``.
    """

    def __init__(self, config: MoETransformerConfig | None = None, **kwargs):
        super().__init__()
        cfg = config or MoETransformerConfig(**kwargs)
        if cfg.width % cfg.num_heads:
            raise ValueError(f"width ({cfg.width}) must be divisible by num_heads ({cfg.num_heads})")
        self.config = cfg
        w = cfg.width
        self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.action_in = nn.Linear(cfg.action_dim, w)
        self.action_pos = nn.Parameter(torch.randn(cfg.horizon, w) * 0.02)
        self.obs_in = nn.Linear(cfg.obs_dim, w)
        self.frame_embed = nn.Parameter(torch.randn(cfg.n_obs_steps, w) * 0.02)
        self.lang_in = nn.Linear(cfg.lang_dim, w)
        self.blocks = nn.ModuleList(_Block(cfg) for _ in range(cfg.depth))
        self.norm_out = nn.RMSNorm(w)
        self.head = nn.Linear(w, cfg.action_dim)
        self._routing_cache: RoutingCache | None = None
        self._memo_depth = 0  # > 0 inside reuse_kernels()
        self._memo = RoutingCache({})
        self._memo_key: tuple | None = None
        self.last_aux: dict = {}

    def noise_embedding(self, timesteps: torch.Tensor) -> torch.Tensor:
        """The noise-level token ``[B, width]`` (the routers' only input)."""
        return self.time_mlp(timestep_embedding(timesteps, self.config.width))

    @torch.no_grad()
    def precompute_routing(self, timesteps) -> RoutingCache:
        """Experts and gates of every block for each timestep (e.g. a DDIM scheduler's ``timesteps``)."""
        t = torch.as_tensor(timesteps, device=self.action_pos.device).flatten()
        emb = self.noise_embedding(t)
        routes = [block.moe.route(emb)[:2] for block in self.blocks]
        idx = torch.stack([r[0] for r in routes])  # [depth, T, k]
        gates = torch.stack([r[1] for r in routes])
        return RoutingCache(
            {int(tv): (idx[:, i].cpu(), gates[:, i].cpu()) for i, tv in enumerate(t.tolist())}
        )

    @contextlib.contextmanager
    def cached_routing(self, timesteps):
        """Use precomputed routing for the calls inside the ``with`` block (computed on entry)."""
        previous = self._routing_cache
        self._routing_cache = self.precompute_routing(timesteps)
        try:
            yield self._routing_cache
        finally:
            self._routing_cache = previous

    def check_horizon(self, horizon: int) -> None:
        """``DiffusionPolicy`` hook: the chunk length must fit the learned action positions."""
        if horizon > self.config.horizon:
            raise ValueError(
                f"horizon {horizon} exceeds the network's action positions ({self.config.horizon})"
            )

    @contextlib.contextmanager
    def reuse_kernels(self):
        """Hook used by ``agents.diffusion_policy.DiffusionPolicy.sample``: inside, the routing of each timestep
        is computed once and memoised, and the memo is kept across calls (chunks) for as long as the time-MLP and
        router weights are unchanged (checked through their in-place version counters, which optimiser steps
        bump)."""
        self._memo_depth += 1
        try:
            yield self
        finally:
            self._memo_depth -= 1

    def _routing_params(self):
        yield from self.time_mlp.parameters()
        for block in self.blocks:
            yield from block.moe.router.parameters()

    def _memoised_routing(self, t: torch.Tensor) -> RoutingCache:
        key = tuple((p.data_ptr(), p._version) for p in self._routing_params())
        if key != self._memo_key:
            self._memo, self._memo_key = RoutingCache({}), key
        missing = sorted({int(v) for v in t.tolist()} - set(self._memo.table))
        if missing:
            self._memo.table.update(self.precompute_routing(missing).table)
        return self._memo

    def _context(self, obs_tokens: torch.Tensor, lang_tokens: torch.Tensor | None) -> torch.Tensor:
        if obs_tokens.dim() == 4:
            if obs_tokens.shape[1] > self.config.n_obs_steps:
                raise ValueError(
                    f"got {obs_tokens.shape[1]} observation frames, n_obs_steps={self.config.n_obs_steps}"
                )
            obs = self.obs_in(obs_tokens) + self.frame_embed[: obs_tokens.shape[1], None]
            obs = obs.flatten(1, 2)
        elif obs_tokens.dim() == 3:
            obs = self.obs_in(obs_tokens)
        else:
            raise ValueError(f"obs_tokens must be [B, K, D] or [B, To, K, D], got {tuple(obs_tokens.shape)}")
        if lang_tokens is None:
            return obs
        if lang_tokens.dim() == 2:
            lang_tokens = lang_tokens.unsqueeze(1)
        return torch.cat([obs, self.lang_in(lang_tokens.to(obs.dtype))], dim=1)

    def forward(
        self,
        noisy_actions: torch.Tensor,
        timesteps: torch.Tensor,
        obs_tokens: torch.Tensor,
        lang_tokens: torch.Tensor | None = None,
        routing: RoutingCache | None = None,
        return_aux: bool = False,
    ):
        cfg = self.config
        b, tp, a = noisy_actions.shape
        if a != cfg.action_dim or tp > cfg.horizon:
            raise ValueError(
                f"noisy_actions must be [B, <= {cfg.horizon}, {cfg.action_dim}], got {(b, tp, a)}"
            )
        t = torch.as_tensor(timesteps, device=noisy_actions.device)
        t = t.expand(b) if t.dim() == 0 else t.reshape(b)
        temb = self.noise_embedding(t)
        x = torch.cat([temb.unsqueeze(1), self.action_in(noisy_actions) + self.action_pos[:tp]], dim=1)
        context = self._context(obs_tokens, lang_tokens)
        mask = None
        if cfg.causal:
            mask = torch.ones(tp + 1, tp + 1, dtype=torch.bool, device=x.device).triu(1)  # True = blocked
        routing = routing if routing is not None else self._routing_cache
        if routing is None and self._memo_depth > 0 and not torch.is_grad_enabled():
            routing = self._memoised_routing(t)
        routes = routing.lookup(t) if routing is not None else None
        balance = x.new_zeros(())
        used = []
        for d, block in enumerate(self.blocks):
            if routes is None:
                indices, gates, probs = block.moe.route(temb)
                balance = balance + block.moe.balance_loss(indices, probs) / len(self.blocks)
            else:
                indices, gates = routes[d]
            used.append(indices)
            x = block(x, context, mask, indices, gates.to(x.dtype))
        out = self.head(self.norm_out(x[:, 1:]))
        self.last_aux = {"moe_balance": balance, "expert_indices": torch.stack(used)}
        return (out, self.last_aux) if return_aux else out


class TokenConditionMoENet(nn.Module):
    """Adapter for ``agents.diffusion_policy.DiffusionPolicy``'s ``noise_net(sample, timestep, condition)``.

    ``condition`` is a TensorDict ``[B]`` in token form, as ``encoders.diffuview.observation`` writes it:
    ``tokens`` ``[B, To, K, obs_dim]`` (or ``[B, K, obs_dim]``) and, optionally, ``instruction`` ``[B, lang_dim]``;
    they go to ``MoETransformerNoiseNet`` as observation and language tokens. ``reuse_kernels``/``check_horizon``
    are forwarded; the last balance term is ``self.net.last_aux["moe_balance"]``.
    """

    def __init__(self, net: MoETransformerNoiseNet, tokens_key: str = "tokens", lang_key: str | None = "instruction"):
        super().__init__()
        self.net, self.tokens_key, self.lang_key = net, tokens_key, lang_key

    def check_horizon(self, horizon: int) -> None:
        self.net.check_horizon(horizon)

    def reuse_kernels(self):
        return self.net.reuse_kernels()

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, condition) -> torch.Tensor:
        lang = condition.get(self.lang_key, None) if self.lang_key is not None else None
        return self.net(sample, timestep, condition[self.tokens_key], lang)
