"""``make_env``: one call from a task name to a TorchRL env with RGB, depth, point cloud and camera matrices.

Pipeline (all inside ``MujocoTaskEnv``'s step, for speed; ManiSkill tasks: ``ManiSkillTaskEnv``, the same keys): simulator step -> one-pass RGB-D render of each view ->
``FusedPointCloud`` (valid pixels back-projected with cached rays, fused over views in the world frame, cropped to the
task workspace box, FPS to N) -> only the keys asked for. The result is bit-identical to composing the public
``DepthToPointCloud`` -> ``CropPointCloud`` -> ``FarthestPointSample`` transforms on the base env (tested), which
remain the composable API for other tensordicts.
"""

from __future__ import annotations

from torchrl.envs import EnvBase
from torchrl.envs.transforms import TransformedEnv

from envs.cameras import as_camera_specs
from envs.env_layers import env_layers
from envs.maniskill_env import ManiSkillTaskEnv
from envs.mujoco_task_env import MujocoSim, MujocoTaskEnv
from envs.task_env import RENDER_KEYS, TaskEnv
from envs.tasks import get_task
from envs.transforms import FusedPointCloud

ALL_OBSERVATIONS = ("agent_pos", "episode_progress", "pixels", "depth", "point_cloud", "intrinsics", "extrinsics")


def make_env(
    task: str,
    cameras=None,
    image_size: tuple[int, int] = (84, 84),
    num_points: int = 512,
    point_cloud_rgb: bool = True,
    observations=ALL_OBSERVATIONS,
    seed: int | None = None,
    device="cpu",
    max_episode_steps: int | None = None,
    fps_backend: str = "auto",
    sim_backend: str | None = None,
) -> EnvBase:
    """Build the env of ``task`` (see ``envs.list_tasks()``).

    Args:
        task: e.g. ``"adroit/door"`` or ``"metaworld/button-press-v3"``.
        cameras: ``None`` (task default), a camera name, a ``CameraSpec`` or a list of them (V stacked views).
        image_size: ``(H, W)``.
        num_points: FPS target N of the point cloud (fused over all cameras, cropped to the workspace box).
        point_cloud_rgb: ``[N, 6]`` xyz + rgb in [0, 1], else ``[N, 3]``.
        observations: subset of ``agent_pos, episode_progress, pixels, depth, point_cloud, intrinsics, extrinsics``.
        seed: episode-seed generator seed (same seed -> same initial states); ``None`` = random.
        device: device of the output tensors.
        max_episode_steps: truncation length (``None`` = the task's default, 200).
        fps_backend: ``"auto"`` (fpsample on CPU, torch on CUDA), ``"fpsample"``, ``"fpsample_exact"``, ``"torch"``.
        sim_backend: ManiSkill tasks only: ``"physx_cpu"`` (the default) or ``"physx_cuda"`` (needs CUDA); see
            docs/maniskill.md.

    Returns:
        A ``TransformedEnv``; ``env.base_env.sim`` (or ``get_sim(env)``) is the simulator handle, ``env.task``
        the ``TaskSpec``, ``env.instruction`` the instruction, ``env.set_camera_shift(...)`` moves a camera from
        the next reset on.
    """
    spec = get_task(task)
    observations = tuple(observations)
    bad = [k for k in observations if k not in ALL_OBSERVATIONS]
    if bad:
        raise ValueError(f"unknown observation keys {bad}; valid: {list(ALL_OBSERVATIONS)}")
    if "point_cloud" in observations and int(num_points) <= 0:
        raise ValueError(f"num_points must be positive, got {num_points}")
    if sim_backend is not None and spec.suite != "maniskill":
        raise ValueError(f"sim_backend is a ManiSkill option; {spec.name} is a MuJoCo task")
    point_cloud = None
    if "point_cloud" in observations:
        point_cloud = FusedPointCloud(num_points, *spec.workspace_box, rgb=point_cloud_rgb, backend=fps_backend)
    cameras = as_camera_specs(cameras, spec.default_camera)
    if spec.suite == "maniskill":
        return _make_maniskill_env(
            spec, cameras, image_size, observations, seed, device, max_episode_steps, point_cloud,
            sim_backend or "physx_cpu",
        )
    sim = _make_sim(spec, seed, max_episode_steps)
    try:
        base = MujocoTaskEnv(
            spec,
            sim,
            cameras,
            image_size=image_size,
            observations=observations,
            seed=seed,
            max_episode_steps=max_episode_steps,
            device=device,
            point_cloud=point_cloud,
        )
    except Exception:
        sim.close()
        raise
    return TransformedEnv(base)  # a TransformedEnv, so callers can append transforms and reach env.base_env


def _make_maniskill_env(
    spec, cameras, image_size, observations, seed, device, max_episode_steps, point_cloud, sim_backend
) -> EnvBase:
    from envs.maniskill_sim import ManiSkillSim  # imports mani_skill only here

    sim = ManiSkillSim(spec, image_size=image_size, sim_backend=sim_backend)
    try:
        base = ManiSkillTaskEnv(
            spec, sim, cameras, image_size=image_size, observations=observations, seed=seed,
            max_episode_steps=max_episode_steps, device=device, point_cloud=point_cloud,
        )
    except Exception:
        sim.close()
        raise
    return TransformedEnv(base)


def _make_sim(spec, seed, max_episode_steps) -> MujocoSim:
    if spec.suite == "adroit":
        from envs.adroit import AdroitSim

        return AdroitSim(spec)
    if spec.suite == "metaworld":
        from envs.metaworld import MetaWorldSim

        return MetaWorldSim(spec, seed=seed, max_episode_steps=max_episode_steps)
    if spec.suite == "dmc":
        from envs.dmc_env import DMCSim

        return DMCSim(spec)
    raise ValueError(f"no env builder for suite {spec.suite!r}")  # pragma: no cover


def get_sim(env: EnvBase):
    """The simulator handle (``.gym_env``, ``.data``, ``.episode_index``, ``.episode_seed``; MuJoCo's also
    ``.model``) of an env built by ``make_env`` (through any number of ``TransformedEnv`` layers): a ``MujocoSim``
    or an ``envs.maniskill_sim.ManiSkillSim``."""
    for layer in env_layers(env):
        if isinstance(layer, TaskEnv):
            return layer.sim
    raise ValueError(
        f"{type(env).__name__} does not wrap a MujocoTaskEnv or ManiSkillTaskEnv (was it built by envs.make_env?)"
    )


__all__ = ["ALL_OBSERVATIONS", "RENDER_KEYS", "get_sim", "make_env"]
