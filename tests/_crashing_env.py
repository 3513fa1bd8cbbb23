"""A tiny TorchRL env for the evaluation-failure tests: it counts steps and can fail mid-episode.

``CountingEnv(crash_after=k, how="raise")`` raises ``RuntimeError`` at its k-th step; ``how="kill"`` makes the
process running it SIGKILL itself there and ``how="hang"`` makes it sleep for an hour (both only in a
``ParallelEnv`` worker), and only in copies seeded with an odd seed, i.e. copy 1 of an even base seed. ``make_counting_env`` is module-level so spawned workers can build it.
"""
from __future__ import annotations

import os
import signal
import time

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

OBS_DIM = 4


class CountingEnv(EnvBase):
    """``agent_pos`` = the step count (x4), reward 1, never ``success``; ends at ``max_steps``."""

    def __init__(self, crash_after: int | None = None, how: str = "raise", max_steps: int = 6) -> None:
        super().__init__(batch_size=())
        self.crash_after, self.how, self.max_steps = crash_after, how, max_steps
        self.t, self.seed = 0, 0
        self.observation_spec = Composite(agent_pos=Unbounded((OBS_DIM,)),
                                          success=Categorical(2, shape=(1,), dtype=torch.bool))
        self.action_spec = Unbounded((OBS_DIM,))
        self.reward_spec = Unbounded((1,))

    def _obs(self) -> TensorDict:
        return TensorDict({"agent_pos": torch.full((OBS_DIM,), float(self.t)),
                           "success": torch.zeros(1, dtype=torch.bool)}, batch_size=())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.t = 0
        out = self._obs()
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.t += 1
        if self.crash_after is not None and self.t >= self.crash_after:
            if self.how == "kill" and self.seed % 2 == 1:
                os.kill(os.getpid(), signal.SIGKILL)
            elif self.how == "hang" and self.seed % 2 == 1:
                time.sleep(3600)
            elif self.how == "raise":
                raise RuntimeError(f"simulated env crash at step {self.t}")
        out = self._obs()
        done = torch.tensor([self.t >= self.max_steps])
        out.set("reward", torch.ones(1))
        out.set("done", done)
        out.set("terminated", done.clone())
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.seed = int(seed or 0)


def make_counting_env(crash_after: int | None = None, how: str = "raise", max_steps: int = 6) -> CountingEnv:
    return CountingEnv(crash_after, how, max_steps)
