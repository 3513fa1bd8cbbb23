"""The EMA (torch's AveragedModel + Diffusion Policy's decay schedule) gives exactly the numbers of the per-parameter
update rl4d used before it: same decays, bit-identical weights, copied buffers, and a restored EMA goes on alike."""
from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from agents.training.ema import EMA


class _Tiny(nn.Module):
    """Two layers, one frozen parameter and a buffer the training changes (like a call counter)."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 2))
        self.frozen = nn.Parameter(torch.randn(4), requires_grad=False)
        self.register_buffer("seen", torch.zeros((), dtype=torch.int64))
        self.register_buffer("scale", torch.ones(2))


class _ReferenceEMA:
    """The update rl4d wrote by hand before AveragedModel: lerp trainable floats, copy the rest and the buffers."""

    def __init__(self, model, power, max_decay, min_decay, inv_gamma):
        self.source, self.model = model, copy.deepcopy(model)
        self.power, self.max_decay, self.min_decay, self.inv_gamma = power, max_decay, min_decay, inv_gamma
        self.k = 0

    def decay(self) -> float:
        if self.k == 0:
            return 0.0
        value = 1.0 - (1.0 + self.k / self.inv_gamma) ** -self.power
        return float(min(max(value, self.min_decay), self.max_decay))

    @torch.no_grad()
    def update(self) -> float:
        d = self.decay()
        src = dict(self.source.named_parameters())
        for name, p_ema in self.model.named_parameters():
            if src[name].requires_grad:
                p_ema.lerp_(src[name].detach(), 1.0 - d)
            else:
                p_ema.copy_(src[name].detach())
        src_buffers = dict(self.source.named_buffers())
        for name, b_ema in self.model.named_buffers():
            b_ema.copy_(src_buffers[name])
        self.k += 1
        return d


@torch.no_grad()
def _train_step(model: _Tiny, gen: torch.Generator) -> None:
    """A stand-in optimiser step: move the trainable weights, change the buffers."""
    for p in model.net.parameters():
        p.add_(torch.randn(p.shape, generator=gen) * 0.1)
    model.seen += 1
    model.scale.mul_(1.01)


@pytest.mark.parametrize("settings", [
    {"power": 0.75, "max_decay": 0.9999, "min_decay": 0.0, "inv_gamma": 1.0},  # rl4d's / DP3's default
    {"power": 0.75, "max_decay": 0.6, "min_decay": 0.3, "inv_gamma": 2.0},  # both clips reached
])
def test_ema_matches_the_hand_written_update_bit_for_bit(settings):
    torch.manual_seed(0)
    model = _Tiny()
    ema, ref = EMA(model, **settings), _ReferenceEMA(model, **settings)
    gen = torch.Generator().manual_seed(1)
    decays = []
    for _ in range(60):
        _train_step(model, gen)
        decays.append(ema.update())
        assert decays[-1] == ref.update()
        for (name, a), b in zip(ema.model.state_dict().items(), ref.model.state_dict().values()):
            assert torch.equal(a, b), name
    assert ema.num_updates == 60 and decays[0] == 0.0
    assert settings["min_decay"] in decays[1:] or settings["min_decay"] == 0.0
    assert settings["max_decay"] in decays or settings["max_decay"] > 0.99
    # the average lags the raw weights, the buffers do not
    assert not torch.equal(ema.model.net[0].weight, model.net[0].weight)
    assert int(ema.model.seen) == 60 and torch.equal(ema.model.scale, model.scale)
    assert not ema.model.training and not any(p.requires_grad for p in ema.model.parameters())


def test_ema_schedule_is_diffusion_policys_power_law():
    ema = EMA(_Tiny())
    assert ema.decay(0) == 0.0
    assert ema.decay(1) == pytest.approx(1 - 2 ** -0.75, abs=1e-12)
    assert ema.decay(999) == pytest.approx(1 - 1000 ** -0.75, abs=1e-12)
    assert ema.decay(10 ** 9) == 0.9999


def test_restored_ema_continues_like_the_uninterrupted_one():
    torch.manual_seed(0)
    model = _Tiny()
    ema = EMA(model)
    gen = torch.Generator().manual_seed(2)
    for _ in range(7):
        _train_step(model, gen)
        ema.update()
    # what a checkpoint keeps: the averaged weights (ema.safetensors) and the counter (state.pt)
    weights, state = copy.deepcopy(ema.model.state_dict()), ema.state_dict()
    assert state == {"num_updates": 7}
    assert set(weights) == set(model.state_dict())  # same keys as the raw model (no "module." prefix)
    restored = EMA(copy.deepcopy(model))
    restored.source = model
    restored.model.load_state_dict(weights)
    restored.load_state_dict(state)
    for _ in range(5):
        _train_step(model, gen)
        assert ema.update() == restored.update()
    for name, value in ema.model.state_dict().items():
        assert torch.equal(value, restored.model.state_dict()[name]), name
