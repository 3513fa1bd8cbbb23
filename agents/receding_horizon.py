"""Receding-horizon execution of an action-chunk predictor, runnable by a TorchRL ``Collector``.

Timeline (``To = n_obs_steps``, ``Ta = n_action_steps``, ``Tp = horizon``; t = current env step)::

    chunk k is planned at env step t = k*Ta (per env, counted from its last reset)
    index:      t-To+1 ... t       t+1  ...  t+Ta-1      ...  t-To+Tp
    obs used:   o_t-To+1 ... o_t                                    (history; repeats o_0 before the start)
    predicted:  a_0    ...  a_To-1  a_To ... a_To+Ta-2   ...  a_Tp-1  (chunk indices)
    executed:               a_To-1  ...     a_To+Ta-2                 (= chunk[To-1 : To-1+Ta], at steps t..t+Ta-1)

e.g. DP3 (To=2, Ta=3, Tp=4): at step 0 the history is [o_0, o_0], chunk[1:4] runs at steps 0, 1, 2; at step 3
the history is [o_2, o_3] and the next chunk[1:4] runs at steps 3, 4, 5.

Two pieces, composed in :class:`RecedingHorizonPolicy` (a ``TensorDictSequential``):

* :class:`ObservationHistory` keeps the last ``To`` frames of each observation key at ``("obs", key)``
  ``[*B, To, ...]`` (the training-window layout) and runs at every step. The history lives in the tensordict,
  which the collector carries from step to step, so the policy object itself is stateless and works for a batch
  of env copies; rows with ``is_init`` (add ``torchrl.envs.InitTracker()`` to the env) restart from their first
  frame. It is our own because TorchRL's ``CatFrames`` is an *env* transform (it would have to be added to every
  eval env with matching settings) and concatenates along a feature dim instead of stacking a time dim.
* TorchRL's ``MultiStepActorWrapper`` handles the action queue: it calls the chunk actor only for the envs that
  need a new plan (every ``Ta`` steps since their last reset, or at a reset), caches ``action_chunk``
  ``[*B, Ta, A]`` and emits one action per step. It fits as is, so we use it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper


class ObservationHistory(TensorDictModuleBase):
    """Keep ``("obs", key)`` = the last ``n_obs_steps`` frames of ``key`` (oldest first), reset by ``is_init``."""

    def __init__(self, obs_keys: Sequence[str], n_obs_steps: int, init_key: str = "is_init", prefix: str = "obs"):
        super().__init__()
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.obs_keys = list(obs_keys)
        self.n_obs_steps = n_obs_steps
        self.init_key = init_key
        self.history_keys = [(prefix, k) for k in self.obs_keys]
        self.in_keys = self.obs_keys + [init_key]
        self.out_keys = list(self.history_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get(self.init_key, None)
        if is_init is None:
            raise KeyError(
                f"{self.init_key!r} missing from the tensordict: append torchrl.envs.InitTracker() to the env so "
                "the policy knows where episodes start"
            )
        nd = tensordict.ndim
        is_init = is_init.reshape(tensordict.shape)
        for key, hkey in zip(self.obs_keys, self.history_keys):
            current = tensordict.get(key)
            repeated = current.unsqueeze(nd).expand(*current.shape[:nd], self.n_obs_steps, *current.shape[nd:])
            previous = tensordict.get(hkey, None)
            if previous is None:
                if not bool(is_init.all()):
                    raise RuntimeError("observation history missing for envs that are not at an episode start")
                history = repeated.clone()
            else:
                shifted = torch.cat([previous.narrow(nd, 1, self.n_obs_steps - 1), current.unsqueeze(nd)], dim=nd)
                mask = is_init.reshape(*is_init.shape, *([1] * (shifted.ndim - nd)))
                history = torch.where(mask, repeated, shifted)
            tensordict.set(hkey, history)
        return tensordict


class ChunkActor(TensorDictModuleBase):
    """Reads ``("obs", key)`` ``[*B, To, ...]``, writes ``action_chunk`` = ``predictor(obs)[:, To-1 : To-1+Ta]``.

    ``predictor({key: [M, To, ...]}) -> [M, Tp, A]``, e.g. ``DiffusionPolicy.predict_action``; with ``generator``
    it is called as ``predictor(obs, generator=generator)``.
    """

    def __init__(self, predictor: Callable, obs_keys: Sequence[str], n_obs_steps: int, n_action_steps: int,
                 generator: torch.Generator | None = None, prefix: str = "obs", chunk_key: str = "action_chunk"):
        super().__init__()
        self.predictor = predictor
        self.obs_keys = list(obs_keys)
        self.start = n_obs_steps - 1
        self.n_action_steps = n_action_steps
        self.generator = generator
        self.in_keys = [(prefix, k) for k in self.obs_keys]
        self.out_keys = [chunk_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.shape
        obs = {k: tensordict.get(ik).reshape(-1, *tensordict.get(ik).shape[len(batch):])
               for k, ik in zip(self.obs_keys, self.in_keys)}
        if self.generator is not None:
            chunk = self.predictor(obs, generator=self.generator)
        else:
            chunk = self.predictor(obs)
        stop = self.start + self.n_action_steps
        if chunk.ndim != 3 or chunk.shape[1] < stop:
            raise ValueError(f"predictor must return [M, Tp >= {stop}, A], got {tuple(chunk.shape)}")
        executed = chunk[:, self.start: stop]
        tensordict.set(self.out_keys[0], executed.reshape(*batch, *executed.shape[1:]))
        return tensordict


class RecedingHorizonPolicy(TensorDictSequential):
    """``ObservationHistory`` then ``MultiStepActorWrapper(ChunkActor)``: one env action per call.

    Args:
        predictor: ``{key: [M, To, ...]} -> [M, Tp, A]`` (a ``DiffusionPolicy``'s ``predict_action``).
        obs_keys: observation keys the predictor reads (at the td root, as the env writes them).
        n_obs_steps, n_action_steps: To and Ta.
        action_key: the env's action key.
        generator: optional torch Generator for reproducible sampling.

    The env must carry ``is_init`` (``TransformedEnv(env, InitTracker())``).
    """

    def __init__(self, predictor: Callable, obs_keys: Sequence[str], n_obs_steps: int, n_action_steps: int,
                 action_key: str = "action", generator: torch.Generator | None = None):
        history = ObservationHistory(obs_keys, n_obs_steps)
        actor = ChunkActor(predictor, obs_keys, n_obs_steps, n_action_steps, generator=generator)
        queue = MultiStepActorWrapper(
            actor, n_steps=n_action_steps, action_keys=[action_key], chunk_keys=["action_chunk"]
        )
        super().__init__(history, queue)
        self.n_obs_steps = n_obs_steps
        self.n_action_steps = n_action_steps

    @classmethod
    def from_policy(cls, policy, generator: torch.Generator | None = None,
                    action_key: str = "action") -> RecedingHorizonPolicy:
        """Wrap a :class:`~agents.diffusion_policy.DiffusionPolicy` with its own To/Ta and obs keys."""
        return cls(policy.predict_action, policy.obs_encoder.obs_keys, policy.n_obs_steps, policy.n_action_steps,
                   action_key=action_key, generator=generator)
