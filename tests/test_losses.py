"""DiffusionLoss keys/masking/set_keys and CompositeLoss weighting, start_step skip and key handling."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from agents.dp3 import DP3Config, make_dp3_agent
from agents.losses.composite import AuxiliaryLoss, CompositeLoss

torch.set_num_threads(1)
SHAPES = {"point_cloud": (32, 3), "agent_pos": (4,)}


def _setup(**cfg):
    torch.manual_seed(0)
    policy, loss = make_dp3_agent(DP3Config.quick(down_dims=(16, 32, 64), **cfg), SHAPES, 2)
    td = TensorDict({("obs", "point_cloud"): torch.randn(4, 2, 32, 3), ("obs", "agent_pos"): torch.randn(4, 2, 4),
                     "action": torch.rand(4, 4, 2) * 2 - 1, "action_is_pad": torch.zeros(4, 4, dtype=torch.bool)},
                    [4])
    return policy, loss, td


def test_diffusion_loss_keys_backward_and_encoder_outputs():
    policy, loss, td = _setup()
    out = loss(td)
    assert "loss_diffusion" in out.keys() and out["loss_diffusion"].requires_grad
    assert td["condition"].shape == (4, policy.obs_encoder.out_dim) and td["condition"].requires_grad
    out["loss_diffusion"].backward()
    assert all(p.grad is not None for p in policy.noise_net.parameters())
    assert ("obs", "agent_pos") in loss.in_keys and "action_is_pad" in loss.in_keys


class FixedOutput(torch.nn.Module):
    """Noise-net stand-in returning 0 on valid steps and `garbage` from step 2 on."""

    def __init__(self, garbage):
        super().__init__()
        self.garbage = garbage

    def forward(self, x, t, cond):
        out = torch.zeros_like(x)
        out[:, 2:] = self.garbage
        return out


def test_padded_steps_do_not_count():
    policy, loss, td = _setup()  # "sample" prediction: the target is the normalised clean action
    policy.action_normalizer.fit({"action": torch.tensor([[-1.0, -1.0], [1.0, 1.0]])})  # identity
    td["action_is_pad"][:, 2:] = True
    policy.noise_net = FixedOutput(1e3)
    masked = loss(td)["loss_diffusion"]
    assert torch.allclose(masked, td["action"][:, :2].pow(2).mean())
    td["action_is_pad"][:] = False
    assert loss(td)["loss_diffusion"] > 1e5


def test_set_keys_renames_inputs():
    _, loss, td = _setup()
    td.rename_key_("action", "expert_action")
    loss.set_keys(action="expert_action", condition="cond")
    out = loss(td)
    assert "cond" in td.keys() and torch.isfinite(out["loss_diffusion"])


class ReadsCondition(LossModule):
    """Fake auxiliary: a loss on the condition the main loss wrote; counts its calls."""

    def __init__(self, key="loss_aux"):
        super().__init__()
        self.calls = 0
        self.key = key

    def forward(self, td):
        self.calls += 1
        return TensorDict({self.key: td["condition"].pow(2).mean(), "aux_diag": torch.tensor(1.0)}, [])


def test_composite_weights_schedule_and_skip():
    _, loss, td = _setup()
    aux = ReadsCondition()
    comp = CompositeLoss(loss, [AuxiliaryLoss(aux, weight=0.5, start_step=10, ramp_steps=4)])
    comp.set_step(0)
    out = comp(td.clone(False))
    assert aux.calls == 0 and set(out.keys()) == {"loss_diffusion", "valid_action_fraction"}
    comp.set_step(11)  # second ramp step: 0.5 * 2/4
    t = td.clone(False)
    out = comp(t)
    assert aux.calls == 1
    assert torch.allclose(out["loss_aux"], 0.25 * t["condition"].pow(2).mean())
    assert out["weight_aux"].item() == 0.25 and out["aux_diag"].item() == 1.0
    comp.set_step(100)
    out = comp(td.clone(False))
    assert out["weight_aux"].item() == 0.5
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()  # gradients reach the encoder through the auxiliary too
    assert next(loss.policy.obs_encoder.parameters()).grad is not None


def test_auxiliary_weight_decays_to_zero_and_is_then_skipped():
    _, loss, td = _setup()
    aux = ReadsCondition()
    wrapped = AuxiliaryLoss(aux, weight=1.0, start_step=0, ramp_steps=2, decay_start=10, decay_steps=3)
    weights = [wrapped.weight_at(s) for s in (0, 1, 9, 10, 11, 12, 13, 50)]
    assert weights == [0.5, 1.0, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
    comp = CompositeLoss(loss, [wrapped])
    comp.set_step(13)
    out = comp(td.clone(False))
    assert aux.calls == 0 and "loss_aux" not in out.keys()
    with pytest.raises(ValueError, match="after the ramp"):
        AuxiliaryLoss(aux, weight=1.0, start_step=5, ramp_steps=10, decay_start=8)


def test_composite_rejects_duplicate_keys_and_unwrapped():
    _, loss, td = _setup()
    comp = CompositeLoss(loss, [AuxiliaryLoss(ReadsCondition("loss_diffusion"), 1.0)])
    with pytest.raises(KeyError, match="already taken"):
        comp(td)
    with pytest.raises(TypeError, match="AuxiliaryLoss"):
        CompositeLoss(loss, [ReadsCondition()])
    with pytest.raises(ValueError):
        AuxiliaryLoss(ReadsCondition(), weight=-1)


def test_composite_keys_are_the_union_and_repr_works():
    _, loss, _ = _setup()
    comp = CompositeLoss(loss, [AuxiliaryLoss(ReadsCondition(), 1.0)])  # an auxiliary without declared keys
    assert comp.in_keys == loss.in_keys and comp.out_keys == ["loss_diffusion"]
    assert "CompositeLoss" in repr(CompositeLoss(loss))  # TensorDictModuleBase's repr reads in_keys/out_keys
