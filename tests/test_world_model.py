"""DP4 world model: regressor + renderer overfit a real observation, the deformable MLP learns a rigid motion, and
the DGWM loss's keys, dynamics schedule and gradient paths."""

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from common.camera_geometry import backproject_depth, intrinsics_from_fovy, look_at
from encoders.point_cloud import PointCloudEncoder
from encoders.voxel_encoder import VoxelEncoder
from world_models.deformation import DeformationMLP
from world_models.dgwm_loss import DynamicGaussianWorldModelLoss
from world_models.gaussian_regressor import GaussianRegressor
from world_models.gaussians import Gaussians, axis_angle_to_quaternion, quaternion_multiply

torch.set_num_threads(1)
ARTIFACTS = Path(__file__).parent / "artifacts"


def _window(obs, action, next_obs, obs_steps=2, horizon=4):
    """A batch [1] in the sampler's layout from one real transition (history repeats the first frame)."""
    keys = ("pixels", "depth", "intrinsics", "extrinsics", "point_cloud")
    batch = TensorDict({}, batch_size=[1])
    for key in keys:
        batch["obs", key] = obs[key].unsqueeze(0).unsqueeze(0).expand(1, obs_steps, *obs[key].shape).clone()
        batch["next_obs", key] = next_obs[key].unsqueeze(0).clone()
    actions = action.expand(horizon, -1).clone()
    batch["action"] = actions.unsqueeze(0)
    batch["next_is_pad"] = torch.zeros(1, dtype=torch.bool)
    return batch


def _synthetic_transition(size=64, num_points=512):
    """Fallback scene: a coloured checkerboard floor and a red box face, seen by a look-at camera."""
    k = torch.tensor(intrinsics_from_fovy(50.0, size, size))
    e = torch.tensor(look_at([0.0, -0.8, 0.6], [0.0, 0.0, 0.05]))

    def observe(shift):
        from common.camera_geometry import camera_rays

        rays = camera_rays(k, size, size) @ e[:3, :3].T  # world directions with unit camera z
        origin = e[:3, 3]
        t_floor = -origin[2] / rays[..., 2]
        hit = origin + t_floor.unsqueeze(-1) * rays
        depth = t_floor.clone()
        rgb = torch.where(((hit[..., 0] * 8).floor() + (hit[..., 1] * 8).floor()).remainder(2).bool().unsqueeze(-1),
                          torch.tensor([0.9, 0.9, 0.2]), torch.tensor([0.2, 0.4, 0.9]))
        t_wall = (0.1 + shift - origin[1]) / rays[..., 1]  # plane y = 0.1 + shift, |x| < 0.15, z < 0.2
        wall = origin + t_wall.unsqueeze(-1) * rays
        on_wall = (wall[..., 0].abs() < 0.15) & (wall[..., 2] < 0.2) & (wall[..., 2] > 0) & (t_wall < t_floor)
        depth = torch.where(on_wall, t_wall, depth)
        rgb = torch.where(on_wall.unsqueeze(-1), torch.tensor([0.9, 0.1, 0.1]), rgb)
        pts = backproject_depth(depth, k, e).reshape(-1, 3)
        cols = rgb.reshape(-1, 3)
        idx = torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(0))[:num_points]
        return {"pixels": (rgb * 255).round().to(torch.uint8), "depth": depth, "intrinsics": k, "extrinsics": e,
                "point_cloud": torch.cat((pts[idx], cols[idx]), -1)}

    box = ((-0.6, -0.6, -0.01), (0.6, 0.6, 0.6))
    return observe(0.0), torch.zeros(4), observe(0.05), box


@pytest.fixture(scope="module")
def real_transition():
    """One (obs, action, next_obs) transition of adroit/hammer at 64x64 (synthetic planes if envs is unavailable)."""
    try:
        from envs import make_env
    except Exception:  # envs missing or broken: the world model can still be tested
        return _synthetic_transition() + ("synthetic",)
    env = make_env("adroit/hammer", image_size=(64, 64), num_points=512, seed=0)
    try:
        td = env.reset()
        action = torch.zeros(env.action_spec.shape)
        action[:3] = torch.tensor([0.5, -0.5, 0.5])  # move the arm so the next frame differs
        td["action"] = action
        nxt = env.step(td)["next"]
        obs = {key: td[key] for key in ("pixels", "depth", "intrinsics", "extrinsics", "point_cloud")}
        next_obs = {key: nxt[key] for key in obs}
        box = (env.task.workspace_min, env.task.workspace_max)
    finally:
        env.close()
    return obs, action, next_obs, box, "adroit/hammer"


def test_regressor_and_renderer_overfit_one_observation(real_transition):
    obs, action, next_obs, box, source = real_transition
    batch = _window(obs, action, next_obs)
    torch.manual_seed(0)
    regressor = GaussianRegressor(0, 0, box_min=box[0], box_max=box[1], hidden_dim=96, num_layers=2,
                                  init_scale=0.008, max_scale=0.06)
    deformation = DeformationMLP(regressor.hidden_dim, action.numel(), box_min=box[0], box_max=box[1],
                                 hidden_dim=32, num_layers=1)
    loss_fn = DynamicGaussianWorldModelLoss(regressor, deformation, lambda_3d=1.0, dynamics_start_step=10**9,
                                            workspace_box=box, background=0.0)
    optim = torch.optim.Adam(regressor.parameters(), lr=5e-3)
    history = []
    for _ in range(120):
        out = loss_fn(batch)
        total = out["loss_gaussian_rgb"] + out["loss_gaussian_depth"]
        optim.zero_grad()
        total.backward()
        optim.step()
        history.append(total.item())
    start, end = history[0], min(history[-5:])
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / ".gitignore").write_text("*\n")
    import imageio.v3 as iio

    path = ARTIFACTS / "world_model_overfit.png"
    iio.imwrite(path, loss_fn.render_preview(batch))
    print(f"\n[{source}] overfit loss {start:.4f} -> {end:.4f}; preview (obs | render | depth | render depth | "
          f"next ...): {path}")
    assert end < 0.3 * start
    assert out["gaussian_rgb_l1"] < 0.1  # mean absolute colour error on supervised pixels, in [0, 1] units


def test_deformation_learns_rigid_motion():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    points = (torch.rand(1, 128, 3, generator=gen) - 0.5) * 0.4
    base = Gaussians(points, torch.tensor([1.0, 0, 0, 0]).expand(1, 128, 4), torch.full((1, 128, 3), 0.01),
                     torch.full((1, 128), 0.5), torch.rand(1, 128, 3, generator=gen))
    model = DeformationMLP(0, 4, box_min=(-0.2,) * 3, box_max=(0.2,) * 3, hidden_dim=128, num_layers=3,
                           max_translation=0.2)
    identity = model(base, None, torch.zeros(1, 4))
    assert torch.allclose(identity.means, base.means) and torch.allclose(identity.quats, base.quats)

    def target(action):  # action = (translation xyz, yaw): rotate about z, then translate
        yaw = action[:, 3:4]
        aa = torch.cat((torch.zeros_like(yaw), torch.zeros_like(yaw), yaw), -1)
        q = axis_angle_to_quaternion(aa)
        c, s = torch.cos(yaw), torch.sin(yaw)
        x, y, z = points.unbind(-1)
        rotated = torch.stack((c * x - s * y, s * x + c * y, z.expand_as(c * x)), -1)
        return rotated + action[:, None, :3], quaternion_multiply(q[:, None], base.quats.expand(len(action), -1, -1))

    optim = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for step in range(400):
        action = torch.cat((torch.rand(8, 3) * 0.1 - 0.05, torch.rand(8, 1) * 1.0 - 0.5), -1)
        means, quats = target(action)
        batch = Gaussians(points.expand(8, -1, -1), base.quats.expand(8, -1, -1), base.scales.expand(8, -1, -1),
                          base.opacities.expand(8, -1), base.colors.expand(8, -1, -1))
        pred = model(batch, None, action)
        quat_err = 1 - (pred.quats * quats).sum(-1).abs()
        loss = (pred.means - means).square().sum(-1).mean() + 0.01 * quat_err.mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(loss.item())
    initial = sum(losses[:5]) / 5
    final = sum(losses[-20:]) / 20
    assert final < 0.03 * initial
    # Position error after training: a few millimetres on motions of up to ~9 cm (0.05*sqrt(3) + 0.5 rad * 0.28 m).
    assert math.sqrt(final) < 0.01


def _synthetic_batch(batch=3, obs_steps=2, horizon=4, num_points=96, size=20, action_dim=5, seed=0):
    gen = torch.Generator().manual_seed(seed)
    k = torch.tensor(intrinsics_from_fovy(60.0, size, size))
    e = torch.tensor(look_at([0.0, -0.9, 0.5], [0.0, 0.0, 0.1]))
    cloud = torch.cat(((torch.rand(batch, obs_steps, num_points, 3, generator=gen) - 0.5) * 0.4 + 0.2 * 0,
                       torch.rand(batch, obs_steps, num_points, 3, generator=gen)), -1)
    cloud[..., 2] = cloud[..., 2].abs()
    td = TensorDict({}, batch_size=[batch])
    td["obs", "pixels"] = torch.randint(0, 256, (batch, obs_steps, size, size, 3), generator=gen, dtype=torch.uint8)
    td["obs", "depth"] = 0.8 + 0.4 * torch.rand(batch, obs_steps, size, size, generator=gen)
    td["obs", "intrinsics"] = k.expand(batch, obs_steps, 3, 3).clone()
    td["obs", "extrinsics"] = e.expand(batch, obs_steps, 4, 4).clone()
    td["obs", "point_cloud"] = cloud
    td["next_obs", "pixels"] = torch.randint(0, 256, (batch, size, size, 3), generator=gen, dtype=torch.uint8)
    td["next_obs", "depth"] = 0.8 + 0.4 * torch.rand(batch, size, size, generator=gen)
    td["next_obs", "intrinsics"] = k.expand(batch, 3, 3).clone()
    td["next_obs", "extrinsics"] = e.expand(batch, 4, 4).clone()
    td["action"] = torch.randn(batch, horizon, action_dim, generator=gen)
    td["next_is_pad"] = torch.zeros(batch, dtype=torch.bool)
    return td


def _make_loss(**kwargs):
    box = ((-0.3, -0.3, 0.0), (0.3, 0.3, 0.3))
    local = PointCloudEncoder(in_channels=6, out_dim=16, hidden_dims=(16, 32))
    glob = VoxelEncoder(*box, resolution=8, width=4, feature_dim=8, out_dim=16)
    regressor = GaussianRegressor(local.point_dim, glob.feature_dim, *box, hidden_dim=32, num_layers=2)
    deformation = DeformationMLP(regressor.hidden_dim, 5, *box, hidden_dim=32, num_layers=2)
    kwargs.setdefault("mask_to_workspace", False)
    return DynamicGaussianWorldModelLoss(regressor, deformation, local, glob, **kwargs), local, glob


def _grads_nonzero(module):
    return all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters() if p.requires_grad)


def test_dgwm_loss_keys_schedule_and_gradients():
    loss_fn, local, glob = _make_loss(dynamics_start_step=500)
    batch = _synthetic_batch()
    out = loss_fn(batch)
    expected = {"loss_gaussian_rgb", "loss_gaussian_depth", "loss_dynamics_rgb", "loss_dynamics_depth"}
    assert expected <= set(out.keys())
    assert out["dynamics_active"] == 0 and out["loss_dynamics_rgb"] == 0 and out["loss_dynamics_depth"] == 0
    assert out["loss_gaussian_rgb"] > 0 and out["loss_gaussian_depth"] > 0
    assert int(loss_fn.step) == 1  # auto-step in training mode
    total = sum(out[k] for k in expected)
    total.backward()
    assert _grads_nonzero(loss_fn.regressor) and _grads_nonzero(local.point_mlp) and _grads_nonzero(glob.stem)
    assert all(p.grad is None for p in loss_fn.deformation.parameters())  # frozen out while dynamics are off

    loss_fn.zero_grad()
    loss_fn.set_step(500)
    out = loss_fn(batch)
    assert out["dynamics_active"] == 1 and out["loss_dynamics_rgb"] > 0 and out["loss_dynamics_depth"] > 0
    sum(out[k] for k in expected).backward()
    head = loss_fn.deformation.head
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0  # zero-initialised layer learns
    assert _grads_nonzero(local.point_mlp) and _grads_nonzero(glob.stem)


def test_dgwm_loss_renders_only_its_subbatch():
    loss_fn, local, glob = _make_loss(dynamics_start_step=0, render_subbatch=2, render_size=(12, 12))
    batch = _synthetic_batch()
    cloud = batch["obs", "point_cloud"].requires_grad_(True)
    out = loss_fn(batch)
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    # Only two of the three samples were encoded and rendered; the encoders learn from them.
    assert (cloud.grad[:, -1].flatten(1).abs().sum(-1) > 0).sum() == 2
    assert _grads_nonzero(local.point_mlp) and _grads_nonzero(glob.stem)
    # next_is_pad removes the 4D loss.
    batch["next_is_pad"] = torch.ones(3, dtype=torch.bool)
    assert loss_fn(batch)["loss_dynamics_rgb"] == 0
    preview = loss_fn.render_preview(batch, max_samples=2)
    assert preview.shape == (2 * 12, 8 * 12, 3) and preview.dtype.name == "uint8"


def test_dgwm_loss_errors():
    loss_fn, local, glob = _make_loss()
    with pytest.raises(ValueError, match="global_encoder"):
        DynamicGaussianWorldModelLoss(loss_fn.regressor, loss_fn.deformation, local, None)
    with pytest.raises(ValueError, match="local_encoder"):
        DynamicGaussianWorldModelLoss(loss_fn.regressor, loss_fn.deformation, None, glob)
    with pytest.raises(ValueError, match="not an accepted"):
        loss_fn.set_keys(bogus="x")
