"""RGB-D rendering of a dm_control task: dm_control's ``physics.render`` against rl4d's ``MujocoRGBDRenderer``.

    python benchmarks/dmc_render_speed.py --task finger/turn_easy --size 84 --steps 50 --reps 3

Per step: ``physics`` step + one RGB and one metric depth image of camera 0. dm_control needs two
``physics.render`` calls (RGB, then ``depth=True``) at its default settings; rl4d's renderer reads both from one
``mjr_render`` with MSAA, shadows and reflections off (what ``make_env("dmc/...")`` uses). The two are timed
interleaved, ``reps`` times, in the same process; prints steps/s of each and the ratio.
"""

from __future__ import annotations

import dataclasses
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import tyro


@dataclasses.dataclass
class Config:
    task: str = "finger/turn_easy"
    """dm_control ``domain/task``."""
    size: int = 84
    steps: int = 50
    reps: int = 3


def main(cfg: Config) -> None:
    from dm_control import suite

    from envs.mujoco_renderer import MujocoRGBDRenderer

    domain, task = cfg.task.split("/")
    env = suite.load(domain, task, task_kwargs={"random": 0, "time_limit": float("inf")})
    env.reset()
    physics, action = env.physics, np.zeros(env.action_spec().shape)
    renderer = MujocoRGBDRenderer(physics.model.ptr, cfg.size, cfg.size)
    ways = {
        "dm_control physics.render x2": lambda: (physics.render(cfg.size, cfg.size, camera_id=0),
                                                 physics.render(cfg.size, cfg.size, camera_id=0, depth=True)),
        "rl4d MujocoRGBDRenderer": lambda: renderer.render(physics.data.ptr, 0),
    }
    rates = {name: [] for name in ways}
    for _ in range(cfg.reps):
        for name, render in ways.items():
            render()
            start = time.perf_counter()
            for _ in range(cfg.steps):
                env.step(action)
                render()
            rates[name].append(cfg.steps / (time.perf_counter() - start))
    for name, values in rates.items():
        print(f"{name}: {np.median(values):.1f} steps/s (median of {cfg.reps})")
    dm, ours = (np.median(v) for v in rates.values())
    print(f"rl4d / dm_control: {ours / dm:.1f}x")
    renderer.close()


if __name__ == "__main__":
    main(tyro.cli(Config))
