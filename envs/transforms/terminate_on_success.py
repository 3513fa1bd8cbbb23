"""``TerminateOnSuccess``: an episode ends (``terminated``, ``done``) at the step whose ``success`` is true.

Evaluation counts an episode as solved when it reaches the goal (``EvalConfig.end_at_success``); ending it there
also stops the rollout, so a solved episode costs the steps to success, not the full step limit. TorchRL has no
transform that turns an entry into termination, hence this one.
"""
from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

__all__ = ["TerminateOnSuccess"]


class TerminateOnSuccess(Transform):
    """OR ``success`` (``bool[1]``) into ``terminated`` and ``done`` of every step (reset is unchanged)."""

    def __init__(self, success_key: str = "success") -> None:
        super().__init__(in_keys=[success_key])
        self.success_key = success_key

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        success = next_tensordict.get(self.success_key, None)
        if success is None:
            raise KeyError(f"the env's steps carry no {self.success_key!r} entry; ending episodes at success needs "
                           f"{self.success_key} bool[1] per step (keys: {sorted(map(str, next_tensordict.keys()))})")
        success = success.bool()
        for key in ("terminated", "done"):
            value = next_tensordict.get(key)
            next_tensordict.set(key, value | success.reshape(value.shape))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset
