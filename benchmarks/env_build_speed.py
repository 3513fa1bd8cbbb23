"""Env build speed: how long a MetaWorld env takes to construct, rl4d's direct build vs MetaWorld's own MT1 path.

Every recipe start, evaluation worker and demo collection builds envs, and the test suite builds hundreds. MT1
(``gym.make("Meta-World/MT1", env_name=...)``) resets the env 100 times to draw 50 frozen goal variants that rl4d
never uses; ``envs.metaworld.build_metaworld_env`` builds the same env from its class with one ``set_task`` (the
same observations and rewards, tests/test_metaworld_build.py). Variants, timed interleaved per repetition (median):

* ``mt1``: ``gym.make("Meta-World/MT1", ...)`` (the reference; what rl4d did before);
* ``direct``: ``build_metaworld_env`` (the simulator alone);
* ``make_env``: the whole rl4d env with RGB-D, camera matrices and a 512-point cloud (simulator + renderer).

    python benchmarks/env_build_speed.py [--tasks reach-v3 pick-place-v3 door-open-v3] [--reps 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")


def _mt1(env_id: str) -> None:
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/MT1)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym.make("Meta-World/MT1", env_name=env_id, seed=0).close()


def _direct(env_id: str) -> None:
    from envs.metaworld import build_metaworld_env

    build_metaworld_env(env_id, 0).close()


def _make_env(env_id: str) -> None:
    from envs import make_env

    make_env(f"metaworld/{env_id}", seed=0).close()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["reach-v3", "pick-place-v3", "door-open-v3"])
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args(argv)
    variants = {"mt1": _mt1, "direct": _direct, "make_env": _make_env}
    for task in args.tasks:  # warm up imports and MuJoCo/EGL outside the timing
        for build in variants.values():
            build(task)
    print(f"MetaWorld env build time, median of {args.reps} interleaved reps (ratio = mt1 time / variant time):")
    print("| task | mt1 (s) | direct (s) | make_env (s) | direct vs mt1 | make_env vs mt1 |")
    print("|---|---|---|---|---|---|")
    out = {}
    for task in args.tasks:
        times: dict[str, list[float]] = {name: [] for name in variants}
        for _ in range(args.reps):
            for name, build in variants.items():
                start = time.perf_counter()
                build(task)
                times[name].append(time.perf_counter() - start)
        med = {name: statistics.median(t) for name, t in times.items()}
        out[task] = med
        print(f"| {task} | {med['mt1']:.2f} | {med['direct']:.3f} | {med['make_env']:.3f} | "
              f"{med['mt1'] / med['direct']:.1f}x | {med['mt1'] / med['make_env']:.1f}x |")
    return out


if __name__ == "__main__":
    main()
