"""Env speed: make_env (RGB-D + point cloud) vs the raw simulator doing the same step + render, and FPS cost.

References measured in the same run:
* ``raw_stock``: unwrapped gymnasium env ``step`` + ``mujoco.Renderer`` (same small buffer, no MSAA/shadows/
  reflections) ``render()`` for RGB and again in depth mode (the stock two-call way).
* ``raw_1pass``: the same step + one ``mjr_render`` reading RGB and depth together (what our renderer does).
Ratios > 1 mean make_env is slower. FPS: our ``farthest_point_sample`` vs ``fpsample.bucket_fps_kdline_sampling``
called directly on the same cropped cloud.

    python benchmarks/env_speed.py [--steps 100]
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
from torchrl.envs.utils import step_mdp  # noqa: E402

from envs import get_sim, make_env  # noqa: E402
from envs.transforms import farthest_point_sample  # noqa: E402


def time_make_env(task, hw, steps):
    env = make_env(task, image_size=hw, num_points=512, seed=0)
    td = env.reset()
    action_dim = env.action_spec.shape[-1]
    rng = np.random.default_rng(0)
    actions = torch.from_numpy(rng.uniform(-1, 1, (steps, action_dim)).astype(np.float32))
    t0 = time.perf_counter()
    for i in range(steps):
        td["action"] = actions[i]
        td = step_mdp(env.step(td))
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def time_raw(task, hw, steps, one_pass):
    env = make_env(task, observations=("agent_pos",), seed=0)  # same simulator handle, no rendering
    env.reset()
    sim = get_sim(env)
    m, d, gym_env = sim.model, sim.data, sim.gym_env
    m.vis.global_.offwidth, m.vis.global_.offheight = hw[1], hw[0]
    m.vis.quality.offsamples = 0
    r = mujoco.Renderer(m, *hw)
    r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, env.task.default_camera)
    rgb = np.empty((*hw, 3), np.uint8)
    z = np.empty(hw, np.float32)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, env.action_spec.shape[-1]))
    t0 = time.perf_counter()
    for i in range(steps):
        gym_env.step(actions[i])
        r.update_scene(d, cam)
        if one_pass:
            mujoco.mjr_render(r._rect, r.scene, r._mjr_context)
            mujoco.mjr_readPixels(rgb, z, r._rect, r._mjr_context)
        else:
            r.render()
            r.enable_depth_rendering()
            r.render()
            r.disable_depth_rendering()
    dt = time.perf_counter() - t0
    r.close()
    env.close()
    return steps / dt


def time_fps(task, repeats=30):
    env = make_env(task, image_size=(128, 128), num_points=512, seed=0)
    env = env  # the dense, cropped cloud before FPS:
    base = env.base_env
    td = base.reset()
    for t in env.transform[:2]:
        td = t(td)
    pts, mask = td["point_cloud"], td["point_cloud_mask"]
    xyz = pts[mask][:, :3].numpy()
    env.close()
    t0 = time.perf_counter()
    for _ in range(repeats):
        farthest_point_sample(pts, 512, mask, backend="fpsample")
    ours = (time.perf_counter() - t0) / repeats
    t0 = time.perf_counter()
    for _ in range(repeats):
        fpsample.bucket_fps_kdline_sampling(xyz, 512, h=5, start_idx=0)
    ref = (time.perf_counter() - t0) / repeats
    t0 = time.perf_counter()
    farthest_point_sample(pts, 512, mask, backend="torch")
    torch_ms = time.perf_counter() - t0
    return len(xyz), ours * 1e3, ref * 1e3, torch_ms * 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--tasks", nargs="+", default=["adroit/door", "metaworld/button-press-v3"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    for task in args.tasks:
        for hw in [(84, 84), (128, 128)]:
            ours = time_make_env(task, hw, args.steps)
            stock = time_raw(task, hw, args.steps, one_pass=False)
            onepass = time_raw(task, hw, args.steps, one_pass=True)
            print(
                f"{task:28s} {hw[0]}x{hw[1]}: make_env {ours:6.1f} steps/s | raw_stock {stock:6.1f} "
                f"(ratio {stock / ours:4.2f}) | raw_1pass {onepass:6.1f} (ratio {onepass / ours:4.2f})"
            )
        n, ours_ms, ref_ms, torch_ms = time_fps(task)
        print(
            f"{task:28s} FPS 512 of {n} pts: ours {ours_ms:5.2f} ms | fpsample direct {ref_ms:5.2f} ms "
            f"(ratio {ours_ms / ref_ms:4.2f}) | torch path {torch_ms:6.1f} ms"
        )


if __name__ == "__main__":
    main()
