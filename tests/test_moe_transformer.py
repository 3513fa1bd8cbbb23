"""Noise-conditioned MoE transformer policy head: shapes, causality, top-2 routing, cached routing."""

import pytest
import torch
from diffusers import DDIMScheduler

from agents.networks.moe_transformer import MoETransformerConfig, MoETransformerNoiseNet

torch.set_num_threads(1)
A, TP, K, L = 7, 10, 6, 1


def _net(**kw):
    torch.manual_seed(0)
    cfg = MoETransformerConfig.quick(A, width=64, depth=2, num_heads=4, obs_dim=32, lang_dim=24, **kw)
    return MoETransformerNoiseNet(cfg).eval()


def _inputs(b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, TP, A, generator=g),
        torch.randint(0, 100, (b,), generator=g),
        torch.randn(b, K, 32, generator=g),
        torch.randn(b, L, 24, generator=g),
    )


def test_shapes_and_balance_term():
    net = _net()
    out, aux = net(*_inputs(), return_aux=True)
    assert out.shape == (3, TP, A)
    assert aux["moe_balance"].dim() == 0 and aux["moe_balance"] >= 1.0 - 1e-5  # >= 1, = 1 when balanced
    assert aux["expert_indices"].shape == (2, 3, 2)
    out.sum().backward()
    assert net.blocks[0].moe.router.weight.grad is not None
    # 4-D obs tokens (To frames) and a pooled language vector are accepted too
    x, t, obs, lang = _inputs()
    assert net(x, t, obs.view(3, 2, 3, 32), lang[:, 0]).shape == (3, TP, A)
    with pytest.raises(ValueError):
        net(torch.randn(3, TP, A + 1), t, obs, lang)


def test_causal_action_attention():
    net = _net()
    x, t, obs, lang = _inputs()
    base = net(x, t, obs, lang)
    x2 = x.clone()
    x2[:, 6] += 1.0
    out = net(x2, t, obs, lang)
    torch.testing.assert_close(out[:, :6], base[:, :6])  # earlier tokens can't see a later action
    assert (out[:, 6:] - base[:, 6:]).abs().max() > 1e-4
    acausal = _net(causal=False)
    assert (acausal(x2, t, obs, lang)[:, :6] - acausal(x, t, obs, lang)[:, :6]).abs().max() > 1e-4


def test_routes_top2_of_4_and_depends_only_on_timestep():
    net = _net()
    emb = net.noise_embedding(torch.arange(0, 1000, 37))
    for block in net.blocks:
        idx, gates, _ = block.moe.route(emb)
        assert idx.shape[-1] == 2 and (idx[:, 0] != idx[:, 1]).all()
        assert ((idx >= 0) & (idx < 4)).all()
        torch.testing.assert_close(gates.sum(-1), torch.ones(len(emb)))
        assert (gates > 0).all()
    # routing is the same whatever the observations/actions are
    x, t, obs, lang = _inputs()
    _, aux1 = net(x, t, obs, lang, return_aux=True)
    x2, _, obs2, lang2 = _inputs(seed=7)
    _, aux2 = net(x2, t, obs2, lang2, return_aux=True)
    assert torch.equal(aux1["expert_indices"], aux2["expert_indices"])


def test_cached_routing_equals_uncached_over_ddim_steps():
    net = _net()
    sched = DDIMScheduler(num_train_timesteps=100)
    sched.set_timesteps(10)
    x, _, obs, lang = _inputs()
    uncached = [net(x, t.expand(3), obs, lang) for t in sched.timesteps]
    cache = net.precompute_routing(sched.timesteps)
    cached = [net(x, t.expand(3), obs, lang, routing=cache) for t in sched.timesteps]
    with net.cached_routing(sched.timesteps):
        ctx = [net(x, t.expand(3), obs, lang) for t in sched.timesteps]
    for a, b, c in zip(uncached, cached, ctx):
        torch.testing.assert_close(a, b)
        torch.testing.assert_close(a, c)
    assert net._routing_cache is None
    with pytest.raises(KeyError):
        net(x, torch.full((3,), 3), obs, lang, routing=cache)


def test_paper_defaults():
    cfg = MoETransformerConfig(action_dim=7)
    assert (cfg.depth, cfg.width, cfg.horizon, cfg.n_obs_steps, cfg.num_experts, cfg.top_k) == (
        8,
        768,
        10,
        2,
        4,
        2,
    )


def test_reuse_kernels_memo_matches_and_invalidates_after_update():
    from tensordict import TensorDict

    from agents.networks.moe_transformer import TokenConditionMoENet

    net = _net()
    x, _, obs, lang = _inputs()
    ts = [torch.full((3,), v) for v in (90, 50, 10)]
    plain = [net(x, t, obs, lang) for t in ts]
    with torch.no_grad(), net.reuse_kernels():
        memo = [net(x, t, obs, lang) for t in ts]
    assert sorted(net._memo.table) == [10, 50, 90]
    for a, b in zip(plain, memo):
        torch.testing.assert_close(a, b)
    # an optimiser step changes the routers: the memo must not be reused
    key = net._memo_key
    opt = torch.optim.SGD(net.parameters(), lr=10.0)
    net(x, ts[0], obs, lang).square().mean().backward()
    opt.step()
    fresh = net(x, ts[0], obs, lang)
    with torch.no_grad(), net.reuse_kernels():
        torch.testing.assert_close(net(x, ts[0], obs, lang), fresh.detach())
    assert net._memo_key != key and sorted(net._memo.table) == [90]
    # token-condition adapter for DiffusionPolicy: a TensorDict condition, same output as the token interface
    head = TokenConditionMoENet(net)
    tokens = obs.view(3, 2, 3, 32)
    cond = TensorDict({"tokens": tokens, "instruction": lang.reshape(3, -1)}, [3])
    torch.testing.assert_close(head(x, ts[1], cond), net(x, ts[1], tokens, lang), rtol=0, atol=0)
    assert not torch.equal(head(x, ts[1], cond.exclude("instruction")), head(x, ts[1], cond))  # language is used
    with pytest.raises(ValueError):
        head.check_horizon(11)
    with pytest.raises(KeyError):
        head(x, ts[1], cond.exclude("tokens"))
