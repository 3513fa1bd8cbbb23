"""Env speed: ``make_env`` vs the raw simulator doing the same step + render, measured in the same run.

Per task and image size, each timed for ``--steps`` random actions, repetitions **interleaved** (rep 1 of every
variant, then rep 2, ...) so a busy machine slows all of them alike; the median over ``--reps`` is printed:

* ``raw``: unwrapped gymnasium env ``step`` + ``mujoco.Renderer`` scene update + one ``mjr_render`` reading RGB
  and depth together (same small buffer, no MSAA/shadows/reflections): the floor for an RGB-D env.
* ``hand``: ``raw`` plus the same point cloud computed by hand in numpy (metres, back-projection, crop, FPS).
* ``make_env``: RGB-D + camera matrices + 512-point cloud (``env.step`` + ``step_mdp``, as ``rollout`` does).
  Its ratio to ``raw`` is the whole cost of the point cloud; its ratio to ``hand`` is the framework's overhead.
* ``rgbd``: ``make_env`` without the point cloud.
* ``chain``: the public ``DepthToPointCloud -> CropPointCloud -> FarthestPointSample`` transforms on the base env
  (what ``make_env`` did before the fused path; identical observations).
* ``state``: ``observations=("agent_pos",)`` vs raw ``gym_env.step`` alone.

Ratios > 1 mean slower than the raw reference. Also: FPS cost alone on the cropped cloud.

ManiSkill tasks (``maniskill/...``, on by default when ManiSkill is installed) get their own rows:

* ``raw``: the bare ManiSkill env (``obs_mode="none"``, ``pd_joint_pos``) ``step`` + one picture of its
  ``base_camera`` at the same size (``update_render``, ``take_picture``, reading Color and PositionSegmentation):
  the floor for an RGB-D env;
* ``make_env`` / ``rgbd`` / ``state`` as above;
* ``ms_pointcloud``: ManiSkill's own ``obs_mode="pointcloud"`` (all sensors, dense cloud, no crop or FPS), what one
  would use without rl4d.
The first picture of a process costs ~30-100 s on a CPU Vulkan driver (SAPIEN computes a BRDF lookup table); it
falls into the untimed warm-up.

    python benchmarks/env_speed.py [--steps 100] [--reps 3] [--clock wall|cpu]
    python benchmarks/env_speed.py --tasks maniskill/PickCube-v1 --sizes 64 --steps 10
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import fpsample  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchrl.envs import Compose, TransformedEnv  # noqa: E402
from torchrl.envs.utils import step_mdp  # noqa: E402

from envs import get_sim, get_task, make_env  # noqa: E402
from envs.transforms import CropPointCloud, DepthToPointCloud, FarthestPointSample  # noqa: E402

RENDER = ("pixels", "depth", "intrinsics", "extrinsics")
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
_clock = [time.perf_counter]


def clock() -> float:
    """The benchmark's clock: wall time, or this process's CPU time (all threads, llvmpipe's included), which a
    busy machine disturbs less."""
    return _clock[0]()


class EnvRunner:
    """Times ``steps`` env steps (fresh reset before each repetition, not timed)."""

    def __init__(self, env):
        self.env = env
        self.actions = torch.from_numpy(
            np.random.default_rng(0).uniform(-1, 1, (1000, env.action_spec.shape[-1])).astype(np.float32)
        )

    def __call__(self, steps):
        env = self.env
        td = env.reset()
        t0 = clock()
        for i in range(steps):
            td["action"] = self.actions[i]
            td = step_mdp(env.step(td))
        return steps / (clock() - t0)

    def close(self):
        self.env.close()


class RawRunner:
    """The same simulator, stepped directly; optionally rendered with one ``mjr_render`` + ``mjr_readPixels``."""

    def __init__(self, task, hw):
        self.env = make_env(task, observations=("agent_pos",), seed=0)  # same simulator handle, no rendering
        self.sim = get_sim(self.env)
        self.actions = np.random.default_rng(0).uniform(-1, 1, (1000, self.env.action_spec.shape[-1]))
        self.r = None
        if hw is not None:
            m = self.sim.model
            m.vis.global_.offwidth, m.vis.global_.offheight = hw[1], hw[0]
            m.vis.quality.offsamples = 0
            self.r = mujoco.Renderer(m, *hw)
            self.r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            self.r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            self.cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.env.task.default_camera)
            self.rgb = np.empty((*hw, 3), np.uint8)
            self.z = np.empty(hw, np.float32)

    def make_current(self):
        """Each runner has its own GL context and the others switch theirs in: render into ours."""
        if self.r is not None and self.r._gl_context is not None:
            self.r._gl_context.make_current()

    def __call__(self, steps):
        self.env.reset()
        self.make_current()
        gym_env, d, r, after_render = self.sim.gym_env, self.sim.data, self.r, self.after_render
        t0 = clock()
        for i in range(steps):
            gym_env.step(self.actions[i])
            if r is not None:
                r.update_scene(d, self.cam)
                mujoco.mjr_render(r._rect, r.scene, r._mjr_context)
                mujoco.mjr_readPixels(self.rgb, self.z, r._rect, r._mjr_context)
                after_render()
        return steps / (clock() - t0)

    def after_render(self):
        """Work on the frame just read into ``self.rgb`` / ``self.z`` (none for the raw reference)."""

    def close(self):
        if self.r is not None:
            self.r.close()
        self.env.close()


class HandCloudRunner(RawRunner):
    """``raw`` plus the same point-cloud work written by hand in numpy: z-buffer to metres, back-projection of the
    valid pixels through the camera's rays, world transform, workspace crop, 512-point FPS (fpsample, as
    ``make_env`` uses). ``make_env`` over this ratio is the framework's own overhead (TorchRL step machinery,
    tensors, specs), with the point cloud's inherent cost on both sides."""

    def __init__(self, task, hw, num_points=512):
        super().__init__(task, hw)
        m, cam = self.sim.model, self.cam
        extent = m.stat.extent
        self.near, self.far = m.vis.map.znear * extent, m.vis.map.zfar * extent
        f = 0.5 * hw[0] / np.tan(np.radians(m.cam_fovy[cam]) / 2)
        v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float32) + 0.5  # pixel centres
        self.rays = np.stack([(u - hw[1] / 2) / f, (v - hw[0] / 2) / f, np.ones_like(u)], -1).reshape(-1, 3)
        self.lo, self.hi = (np.asarray(c, np.float32) for c in self.env.task.workspace_box)
        self.num_points = num_points
        self.flip = np.diag([1.0, -1.0, -1.0])

    def after_render(self):
        d, cam = self.sim.data, self.cam
        rgb = np.flipud(self.rgb).copy()
        z = np.flipud(self.z).reshape(-1)
        valid = np.flatnonzero(z > 0)
        depth = (self.near * self.far / (self.near + z[valid] * (self.far - self.near))).astype(np.float32)
        rot = (d.cam_xmat[cam].reshape(3, 3) @ self.flip).astype(np.float32)
        world = (self.rays[valid] * depth[:, None]) @ rot.T + d.cam_xpos[cam].astype(np.float32)
        inside = ((world >= self.lo) & (world <= self.hi)).all(1)
        pts = np.concatenate([world[inside], rgb.reshape(-1, 3)[valid[inside]] / np.float32(255)], 1)
        if len(pts) > self.num_points:
            pts = pts[fpsample.bucket_fps_kdline_sampling(pts[:, :3], self.num_points, h=5, start_idx=0)]
        return pts


def chain_env(task, hw, num_points=512):
    """The pre-fused pipeline: base env renders RGB-D, three public transforms build the cloud."""
    base = make_env(task, image_size=hw, observations=("agent_pos",) + RENDER, seed=0).base_env
    lo, hi = base.task.workspace_box
    return TransformedEnv(
        base, Compose(DepthToPointCloud(), CropPointCloud(lo, hi), FarthestPointSample(num_points))
    )


def fps_cost(task, hw, repeats=30):
    env = chain_env(task, hw)
    td = env.base_env.reset()
    for t in env.transform[:2]:
        td = t(td)
    xyz = td["point_cloud"][td["point_cloud_mask"]][:, :3].numpy().copy()
    env.close()
    if len(xyz) <= 512:
        return len(xyz), 0.0
    t0 = time.perf_counter()
    for _ in range(repeats):
        fpsample.bucket_fps_kdline_sampling(xyz, 512, h=5, start_idx=0)
    return len(xyz), (time.perf_counter() - t0) / repeats * 1e3


class ManiSkillRawRunner:
    """The bare ManiSkill env of an rl4d env's simulator handle, stepped directly with the same (scaled) actions;
    with ``hw``, plus one picture of its ``base_camera`` per step (the camera is built at that size)."""

    def __init__(self, task, hw):
        self.env = make_env(task, observations=("agent_pos",), seed=0, image_size=hw or (84, 84))
        self.sim = get_sim(self.env)
        rng = np.random.default_rng(0)
        self.actions = [torch.as_tensor(self.sim.to_env_action(a), dtype=torch.float32)
                        for a in rng.uniform(-1, 1, (1000, self.env.action_spec.shape[-1]))]
        self.hw = hw

    def __call__(self, steps):
        self.env.reset()
        gym_env = self.sim.gym_env
        camera = gym_env._sensors["base_camera"].camera if self.hw is not None else None
        t0 = clock()
        for i in range(steps):
            gym_env.step(self.actions[i])
            if camera is not None:
                gym_env.scene.update_render(update_sensors=True, update_human_render_cameras=False)
                camera.take_picture()
                camera.get_picture(["Color", "PositionSegmentation"])
        return steps / (clock() - t0)

    def close(self):
        self.env.close()


class ManiSkillPointCloudRunner:
    """ManiSkill's own ``obs_mode="pointcloud"`` env (every sensor at ``hw``), stepped with random actions."""

    def __init__(self, task, hw):
        import gymnasium as gym

        from envs.maniskill_sim import import_maniskill

        import_maniskill()
        self.env = gym.make(get_task(task).env_id, obs_mode="pointcloud", control_mode="pd_joint_pos",
                            render_backend="gpu" if torch.cuda.is_available() else "cpu",
                            sensor_configs={"width": hw[1], "height": hw[0]}).unwrapped
        space = self.env.single_action_space
        self.actions = [torch.as_tensor(a, dtype=torch.float32)
                        for a in np.random.default_rng(0).uniform(space.low, space.high, (1000, space.shape[0]))]

    def __call__(self, steps):
        self.env.reset(seed=0)
        t0 = clock()
        for i in range(steps):
            self.env.step(self.actions[i])
        return steps / (clock() - t0)

    def close(self):
        self.env.close()


def maniskill_rows(task, sizes, steps, reps):
    """Time the ManiSkill variants of ``task`` (interleaved repetitions) and print one row per size."""
    runners = {"state_raw": ManiSkillRawRunner(task, None),
               "state": EnvRunner(make_env(task, observations=("agent_pos",), seed=0))}
    for s in sizes:
        hw = (s, s)
        runners[f"raw{s}"] = ManiSkillRawRunner(task, hw)
        runners[f"make_env{s}"] = EnvRunner(make_env(task, image_size=hw, num_points=512, seed=0))
        runners[f"rgbd{s}"] = EnvRunner(make_env(task, image_size=hw, observations=("agent_pos",) + RENDER, seed=0))
        runners[f"ms_pointcloud{s}"] = ManiSkillPointCloudRunner(task, hw)
    for r in runners.values():  # warm-up: the process's first picture builds SAPIEN's BRDF table
        r(2)
    results = {k: [] for k in runners}
    for _ in range(reps):
        for k, r in runners.items():
            results[k].append(r(steps))
    for r in runners.values():
        r.close()
    med = {k: float(np.median(v)) for k, v in results.items()}
    print(f"{task:28s} state-only: make_env {med['state']:7.1f} steps/s | raw step {med['state_raw']:7.1f} "
          f"(ratio {med['state_raw'] / med['state']:4.2f})")
    for s in sizes:
        raw = med[f"raw{s}"]
        print(f"{task:28s} {s}x{s}: raw step + 1 picture {raw:6.2f} steps/s | make_env {med[f'make_env{s}']:6.2f} "
              f"(ratio {raw / med[f'make_env{s}']:4.2f}) | rgbd {med[f'rgbd{s}']:6.2f} "
              f"(ratio {raw / med[f'rgbd{s}']:4.2f}) | ManiSkill pointcloud mode {med[f'ms_pointcloud{s}']:6.2f} "
              f"(ratio {raw / med[f'ms_pointcloud{s}']:4.2f})")


def _default_tasks() -> list[str]:
    tasks = ["adroit/door", "metaworld/button-press-v3"]
    try:
        import mani_skill  # noqa: F401
    except ImportError:
        print("(ManiSkill is not installed: no ManiSkill rows)")
        return tasks
    return [*tasks, "maniskill/PickCube-v1"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--tasks", nargs="+", default=None, help="default: Adroit door, MetaWorld button-press "
                        "and, when ManiSkill is installed, maniskill/PickCube-v1")
    parser.add_argument("--sizes", nargs="+", type=int, default=[84, 128])
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="wall time, or process CPU time (steadier on a shared machine)")
    args = parser.parse_args()
    _clock[0] = CLOCKS[args.clock]
    torch.set_num_threads(1)
    for task in args.tasks or _default_tasks():
        if task.startswith("maniskill/"):
            maniskill_rows(task, args.sizes, args.steps, args.reps)
            continue
        runners = {"state_raw": RawRunner(task, None), "state": EnvRunner(make_env(task, observations=("agent_pos",), seed=0))}
        for s in args.sizes:
            hw = (s, s)
            runners[f"raw{s}"] = RawRunner(task, hw)
            runners[f"hand{s}"] = HandCloudRunner(task, hw)
            runners[f"make_env{s}"] = EnvRunner(make_env(task, image_size=hw, num_points=512, seed=0))
            runners[f"rgbd{s}"] = EnvRunner(make_env(task, image_size=hw, observations=("agent_pos",) + RENDER, seed=0))
            runners[f"chain{s}"] = EnvRunner(chain_env(task, hw))
        for r in runners.values():  # warm-up (GL contexts, caches)
            r(5)
        results = {k: [] for k in runners}
        for _ in range(args.reps):
            for k, r in runners.items():
                results[k].append(r(args.steps))
        for r in runners.values():
            r.close()
        med = {k: float(np.median(v)) for k, v in results.items()}
        print(
            f"{task:28s} state-only: make_env {med['state']:7.1f} steps/s | raw step {med['state_raw']:7.1f} "
            f"(ratio {med['state_raw'] / med['state']:4.2f})"
        )
        for s in args.sizes:
            raw = med[f"raw{s}"]
            n, fps_ms = fps_cost(task, (s, s))
            print(
                f"{task:28s} {s}x{s}: raw {raw:6.1f} steps/s | make_env {med[f'make_env{s}']:6.1f} "
                f"(ratio {raw / med[f'make_env{s}']:4.2f}; vs same cloud by hand {med[f'hand{s}']:6.1f}: "
                f"{med[f'hand{s}'] / med[f'make_env{s}']:4.2f}) | rgbd {med[f'rgbd{s}']:6.1f} "
                f"(ratio {raw / med[f'rgbd{s}']:4.2f}) | chain {med[f'chain{s}']:6.1f} "
                f"(ratio {raw / med[f'chain{s}']:4.2f}) | FPS alone {fps_ms:4.2f} ms on {n} pts "
                f"({fps_ms * raw / 10:4.1f} % of a raw step)"
            )
    print(f"(medians of {args.reps} interleaved repetitions of {args.steps} steps, {args.clock} clock; "
          f"load {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
