"""MetaWorld v3 experts: the scripted policies shipped with ``metaworld`` as :class:`Controller`s, all 50 tasks.

``metaworld.policies.ENV_POLICY_MAP`` maps each env name (``"button-press-v3"``) to its ``Sawyer<Task>V3Policy``;
every task ``metaworld/<env name>`` is registered from it, so the list follows the installed metaworld.

Where the 39-d observation comes from. The scripted policies read MetaWorld's flat state observation
``[hand xyz (3), gripper opening (1), objects (14), previous frame of those 18, goal xyz (3)]``. Calling the env's
``_get_obs()`` is *not* side-effect free (it shifts the env's frame-stack buffer ``_prev_obs``), so the
controller rebuilds the observation from the unwrapped env's pure getters instead:
``_get_curr_obs_combined_no_goal()`` (current 18 numbers), its own copy of the previous frame (set at reset to the
current frame, exactly as ``SawyerXYZEnv.reset`` does) and ``_get_pos_goal()``. This equals the observation the
env returned, bit for bit (checked in ``tests/test_experts_metaworld.py``), except that the goal is always the
true goal, even in goal-hidden env variants: experts are privileged.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from envs.experts.base import Controller, register_expert

#: Bumped whenever expert behaviour changes; part of the demo cache key (``envs/demos.py``).
EXPERT_VERSION = "metaworld-scripted-1"
TASK_PREFIX = "metaworld/"


def _policy_map() -> dict[str, type]:
    from metaworld.policies import ENV_POLICY_MAP

    return dict(ENV_POLICY_MAP)


def metaworld_expert_tasks() -> list[str]:
    """Every ``metaworld/<env name>`` task with a shipped scripted policy, sorted."""
    return sorted(TASK_PREFIX + name for name in _policy_map())


def raw_observation(gym_env: Any, previous_frame: np.ndarray) -> np.ndarray:
    """MetaWorld's flat 39-d observation (float64) for the current state, without touching the env's buffers.

    ``previous_frame`` is the 18-d current-frame part of the previous observation (at reset: the current frame).
    """
    env = getattr(gym_env, "unwrapped", gym_env)
    current = env._get_curr_obs_combined_no_goal()
    return np.hstack((current, previous_frame, env._get_pos_goal())).astype(np.float64)


class MetaWorldScriptedController(Controller):
    """One shipped ``Sawyer<Task>V3Policy`` driving the simulator's unwrapped MetaWorld env.

    The policies are deterministic functions of the observation, so ``seed`` is unused. Actions are the
    policy's 4-d ``[dx, dy, dz, grab]`` clipped to ``[-1, 1]`` (what the env does with them anyway).
    """

    def __init__(self, env_name: str):
        policies = _policy_map()
        if env_name not in policies:
            raise KeyError(
                f"no MetaWorld scripted policy for {env_name!r}; known: {', '.join(sorted(policies))}"
            )
        self.env_name = env_name
        self.policy = policies[env_name]()
        self._previous_frame: np.ndarray | None = None

    def reset(self, sim: Any, seed: int) -> None:
        env = getattr(sim.gym_env, "unwrapped", sim.gym_env)
        self._previous_frame = np.array(env._get_curr_obs_combined_no_goal(), dtype=np.float64)

    def observation(self, sim: Any) -> np.ndarray:
        """The 39-d observation the policy sees now (see the module docstring)."""
        if self._previous_frame is None:
            raise RuntimeError("MetaWorldScriptedController.act called before reset")
        return raw_observation(sim.gym_env, self._previous_frame)

    def act(self, sim: Any) -> np.ndarray:
        obs = self.observation(sim)
        self._previous_frame = obs[:18].copy()
        with warnings.catch_warnings():  # the shipped policies warn that their gains exceed [-1, 1]; we clip
            warnings.simplefilter("ignore", UserWarning)
            action = np.asarray(self.policy.get_action(obs), dtype=np.float32)
        return np.clip(action, -1.0, 1.0)


def _factory(task_name: str, env: Any) -> MetaWorldScriptedController:
    return MetaWorldScriptedController(task_name.removeprefix(TASK_PREFIX))


for _task in metaworld_expert_tasks():
    register_expert(_task, _factory)
