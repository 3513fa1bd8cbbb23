"""Conditional UNet: horizons, the horizon check, and the fast short-conv path matching the plain one."""

import pytest
import torch

from agents.networks.conditional_unet1d import ConditionalUnet1D, short_conv1d, trimmed_taps

torch.set_num_threads(1)


@pytest.mark.parametrize("horizon", [4, 8, 16])
@pytest.mark.parametrize("blocks", [1, 2])
def test_unet_shapes(horizon, blocks):
    net = ConditionalUnet1D(7, 12, 16, (16, 32, 64), blocks_per_level=blocks)
    x = torch.randn(3, horizon, 7)
    out = net(x, torch.tensor([0, 5, 99]), torch.randn(3, 12))
    assert out.shape == x.shape
    assert net(x, 3, torch.randn(3, 12)).shape == x.shape  # int timestep broadcasts


@pytest.mark.parametrize("horizon", [2, 6, 5])
def test_bad_horizon_is_a_clear_error(horizon):
    net = ConditionalUnet1D(7, 12, 16, (16, 32, 64))
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(1, horizon, 7), 0, torch.randn(1, 12))
    ConditionalUnet1D(7, 12, 16, (16, 32)).check_horizon(2)  # two widths: one down-sample


def test_bad_groups():
    with pytest.raises(ValueError, match="n_groups"):
        ConditionalUnet1D(7, 12, 16, (12, 24), n_groups=8)


@pytest.mark.parametrize("length", [1, 2, 3, 4, 9])
def test_short_conv_equals_conv1d(length):
    w, b, x = torch.randn(6, 5, 5), torch.randn(6), torch.randn(2, 5, length)
    trimmed, used = trimmed_taps(w, length)
    ref = torch.nn.functional.conv1d(x, w, b, padding=2)
    out = short_conv1d(x, trimmed, b, used) if length <= 2 else torch.nn.functional.conv1d(x, w, b, padding=2)
    assert torch.allclose(out, ref, atol=1e-5)


@pytest.mark.parametrize("horizon", [4, 8])
def test_fast_path_same_outputs_and_grads(horizon):
    torch.manual_seed(0)
    ref = ConditionalUnet1D(5, 8, 16, (16, 32, 64), fast_short_conv=False)
    fast = ConditionalUnet1D(5, 8, 16, (16, 32, 64), fast_short_conv=True)
    fast.load_state_dict(ref.state_dict())
    x, t, c = torch.randn(4, horizon, 5), torch.randint(0, 100, (4,)), torch.randn(4, 8)
    out_r, out_f = ref(x, t, c), fast(x, t, c)
    assert torch.allclose(out_r, out_f, atol=1e-5)
    out_r.square().sum().backward()
    out_f.square().sum().backward()
    for (n, pr), pf in zip(ref.named_parameters(), fast.parameters()):
        assert torch.allclose(pr.grad, pf.grad, atol=1e-4, rtol=1e-4), n
    with torch.no_grad(), fast.reuse_kernels():  # kernels trimmed once, reused across calls
        assert torch.allclose(fast(x, t, c), out_f, atol=1e-5)
        assert torch.allclose(fast(x, t, c), out_f, atol=1e-5)
        steps = torch.tensor([90, 50, 3])
        fast.plan_conditioning(steps, c)  # FiLM for all steps at once, same outputs
        for s in steps:
            assert torch.allclose(fast(x, s, c), ref(x, s, c), atol=1e-5)
    with torch.no_grad():  # outside the block weight updates are always seen
        for p in list(fast.parameters()) + list(ref.parameters()):
            p.data.mul_(1.1)
        assert torch.allclose(fast(x, t, c), ref(x, t, c), atol=1e-4)


def test_horizon_drops_padding_only_taps_from_the_parameters():
    """Built for horizon 4, the length-1 and length-2 levels keep 1 and 3 taps as parameters: fewer weights, the
    same outputs and gradients of the kept taps as the full layout, state dicts loading both ways, and a clear error
    for a longer sequence than the one the taps were dropped for."""
    torch.manual_seed(0)
    full = ConditionalUnet1D(5, 8, 16, (16, 32, 64), fast_short_conv=False)
    trim = ConditionalUnet1D(5, 8, 16, (16, 32, 64), horizon=4)
    trim.load_state_dict(full.state_dict())  # full layout -> trimmed (an old checkpoint)
    assert sum(p.numel() for p in trim.parameters()) < 0.7 * sum(p.numel() for p in full.parameters())
    assert {m.weight.shape[-1] for m in trim.modules() if hasattr(m, "full_kernel_size")} == {1, 3, 5}
    x, t, c = torch.randn(4, 4, 5), torch.randint(0, 100, (4,)), torch.randn(4, 8)
    out_full, out_trim = full(x, t, c), trim(x, t, c)
    assert torch.allclose(out_full, out_trim, atol=1e-5)
    out_full.square().sum().backward()
    out_trim.square().sum().backward()
    for (name, pf), pt in zip(full.named_parameters(), trim.parameters()):
        k_full, k_trim = pf.shape[-1], pt.shape[-1]
        cut = (k_full - k_trim) // 2 if pf.ndim == 3 and k_full != k_trim else 0
        grad = pf.grad[..., cut: k_full - cut] if cut else pf.grad
        assert torch.allclose(grad, pt.grad, atol=1e-4, rtol=1e-4), name
        if cut:  # the dropped taps only ever met zero padding: their gradient was exactly zero
            assert pf.grad[..., :cut].abs().max() == 0
    back = ConditionalUnet1D(5, 8, 16, (16, 32, 64), fast_short_conv=False)
    back.load_state_dict(trim.state_dict())  # trimmed -> full layout (zeros in the dropped taps)
    assert torch.equal(back(x, t, c), out_full.detach()) or torch.allclose(back(x, t, c), out_full, atol=1e-6)
    with pytest.raises(ValueError, match="built for horizon 4"):
        trim(torch.randn(1, 8, 5), 0, torch.randn(1, 8))
