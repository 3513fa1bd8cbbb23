"""Normaliser round trip, DDIM consistency with a perfect predictor, determinism, and real training steps."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from agents.diffusion_policy import DiffusionPolicy
from agents.dp import DPConfig, make_dp_agent
from agents.dp3 import DP3Config, make_dp3_agent
from common.normalizer import MinMaxNormalizer
from encoders.observation import ObservationEncoder
from encoders.state import StateEncoder

torch.set_num_threads(1)
SHAPES = {"point_cloud": (64, 6), "agent_pos": (5,)}


def _batch(b=6, horizon=4, action_dim=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        ("obs", "point_cloud"): torch.rand(b, 2, 64, 6, generator=g),
        ("obs", "agent_pos"): torch.randn(b, 2, 5, generator=g),
        "action": torch.randn(b, horizon, action_dim, generator=g),
        "action_is_pad": torch.zeros(b, horizon, dtype=torch.bool),
    }, [b])


def test_normalizer_round_trip_constant_dims_and_state_dict():
    data = {"action": torch.cat([torch.randn(50, 3) * 5 + 2, torch.full((50, 1), 0.7)], -1),
            "point_cloud": torch.rand(10, 20, 6) * 3}
    norm = MinMaxNormalizer({"action": 4, "point_cloud": 3}).fit(data)
    a = norm.normalize("action", data["action"])
    assert a[:, :3].min() >= -1 - 1e-6 and a[:, :3].max() <= 1 + 1e-6
    assert torch.allclose(a[:, :3].amin(0), -torch.ones(3)) and torch.allclose(a[:, :3].amax(0), torch.ones(3))
    assert torch.isfinite(a).all() and torch.all(a[:, 3] == 0)  # constant dim -> 0
    assert torch.allclose(norm.unnormalize("action", a), data["action"], atol=1e-5)
    pc = norm.normalize("point_cloud", data["point_cloud"])
    assert torch.equal(pc[..., 3:], data["point_cloud"][..., 3:])  # rgb untouched
    assert torch.allclose(norm.unnormalize("point_cloud", pc), data["point_cloud"], atol=1e-5)
    fresh = MinMaxNormalizer({"action": 4, "point_cloud": 3})
    fresh.load_state_dict(norm.state_dict())
    assert bool(fresh.fitted) and torch.equal(fresh.normalize("action", data["action"]), a)
    with pytest.raises(KeyError, match="known keys"):
        norm.normalize("agent_pos", a)


class PerfectNet(nn.Module):
    """Knows the target x0 and returns the exact epsilon or x0 for any noisy sample."""

    def __init__(self, x0, alphas_cumprod, prediction_type):
        super().__init__()
        self.x0, self.abar, self.kind = x0, alphas_cumprod, prediction_type

    def forward(self, x, t, cond):
        if self.kind == "sample":
            return self.x0.expand_as(x)
        abar = self.abar[int(t)]
        return (x - abar.sqrt() * self.x0) / (1 - abar).sqrt()


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("steps", [10, 3])
def test_ddim_recovers_target_with_perfect_predictor(prediction_type, steps):
    enc = ObservationEncoder({"agent_pos": StateEncoder(5, (8,))}, {"agent_pos": (5,)}, n_obs_steps=2)
    x0 = torch.rand(1, 4, 3) * 1.8 - 0.9
    policy = DiffusionPolicy(enc, nn.Identity(), 3, 4, 2, 3, num_inference_steps=steps,
                             prediction_type=prediction_type)
    policy.noise_net = PerfectNet(x0, policy.sample_scheduler.alphas_cumprod, prediction_type)
    out = policy.sample(torch.zeros(2, 16), generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, x0.expand(2, -1, -1), atol=1e-4)


def test_predict_action_shape_denormalised_and_deterministic():
    torch.manual_seed(0)
    policy, _ = make_dp3_agent(DP3Config.quick(down_dims=(16, 32, 64), blocks_per_level=1), SHAPES, 3)
    demos = {"action": torch.rand(100, 3) * 10 + 50, "agent_pos": torch.randn(100, 5),
             "point_cloud": torch.rand(100, 64, 6), "is_terminal_obs": torch.zeros(100, 1, dtype=torch.bool)}
    demos["action"][-1] = 0.0  # a terminal-observation row: its zero action must not widen the action range
    demos["is_terminal_obs"][-1] = True
    policy.fit_normalizers(demos)
    assert torch.allclose(policy.unnormalize_action(-torch.ones(3)), demos["action"][:-1].amin(0), atol=1e-4)
    td = _batch(2)
    a1 = policy.predict_action(td, generator=torch.Generator().manual_seed(3))
    a2 = policy.predict_action(td, generator=torch.Generator().manual_seed(3))
    a3 = policy.predict_action(td, generator=torch.Generator().manual_seed(4))
    assert a1.shape == (2, 4, 3) and torch.equal(a1, a2) and not torch.equal(a1, a3)
    assert a1.min() >= 50 - 1e-3 and a1.max() <= 60 + 1e-3  # clip_sample keeps it inside the demo range


def test_condition_computed_once_per_chunk():
    policy, _ = make_dp3_agent(DP3Config.quick(down_dims=(16, 32, 64)), SHAPES, 3)
    calls = []
    policy.obs_encoder.encoders["point_cloud"].register_forward_hook(lambda *a: calls.append(1))
    policy.predict_action(_batch(2))
    assert len(calls) == 1


def _train(seed, steps=40):
    torch.manual_seed(seed)
    policy, loss = make_dp3_agent(DP3Config.quick(down_dims=(32, 64, 128)), SHAPES, 3)
    td = _batch(16, seed=1)
    # a learnable task: the action chunk is a function of the state
    td["action"] = td["obs", "agent_pos"][:, -1:, :3].expand(-1, 4, -1) * torch.tensor([1.0, 2.0, 3.0])
    policy.fit_normalizers({"action": td["action"].reshape(-1, 3), "agent_pos": td["obs", "agent_pos"],
                            "point_cloud": td["obs", "point_cloud"]})
    opt = torch.optim.AdamW(loss.parameters(), lr=1e-3)
    losses = []
    for _ in range(steps):
        out = loss(td.clone(False))
        opt.zero_grad()
        out["loss_diffusion"].backward()
        opt.step()
        losses.append(out["loss_diffusion"].item())
    return losses, policy


def test_training_reduces_loss_and_is_deterministic():
    losses, _ = _train(0)
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.5 * first, (first, last)
    again, _ = _train(0, steps=5)
    assert again == losses[:5]


def test_dp_agent_builds_and_trains_one_step():
    torch.manual_seed(0)
    policy, loss = make_dp_agent(DPConfig.quick(horizon=8, n_action_steps=4), {"pixels": (48, 48, 3),
                                                                              "agent_pos": (5,)}, 3)
    td = TensorDict({("obs", "pixels"): torch.randint(0, 256, (2, 2, 48, 48, 3), dtype=torch.uint8),
                     ("obs", "agent_pos"): torch.randn(2, 2, 5), "action": torch.randn(2, 8, 3),
                     "action_is_pad": torch.zeros(2, 8, dtype=torch.bool)}, [2])
    out = loss(td)
    out["loss_diffusion"].backward()
    assert policy.obs_encoder.encoders["pixels"].trunk.stem[0].weight.grad.abs().sum() > 0
    policy.eval()
    assert policy.predict_action(td).shape == (2, 8, 3)


def test_dp3_with_episode_clock_reads_it():
    shapes = {**SHAPES, "episode_progress": (1,)}
    policy, loss = make_dp3_agent(DP3Config.quick(down_dims=(16, 32, 64), clock_key="episode_progress"), shapes, 3)
    assert "episode_progress" in policy.obs_encoder.obs_keys
    batch = _batch()
    batch["obs", "episode_progress"] = torch.rand(6, 2, 1)
    policy.eval()
    early = policy.obs_encoder(batch.clone())["condition"]
    batch["obs", "episode_progress"] = batch["obs", "episode_progress"] + 0.3
    assert not torch.allclose(early, policy.obs_encoder(batch.clone())["condition"])
    assert torch.isfinite(loss(batch)["loss_diffusion"])


def test_config_validation():
    with pytest.raises(ValueError, match="multiple of 4"):
        DP3Config.paper(horizon=6)
    with pytest.raises(ValueError, match="horizon"):
        DP3Config.paper(n_action_steps=4)
    with pytest.raises(ValueError, match="prediction_type"):
        DPConfig.quick(prediction_type="v")
    with pytest.raises(KeyError, match="point_cloud"):
        make_dp3_agent(DP3Config.quick(), {"agent_pos": (5,)}, 3)
    with pytest.raises(ValueError, match="1x1"):
        make_dp_agent(DPConfig.quick(), {"pixels": (32, 32, 3), "agent_pos": (5,)}, 3)
