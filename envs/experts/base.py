"""The expert interface: privileged-state controllers wrapped as TorchRL policies, and the expert registry.

An expert has two halves:

* a :class:`Controller` -- plain numpy code for one task that reads the simulator's privileged state (MuJoCo
  ``model``/``data``, the unwrapped gymnasium env) and returns an env-normalised action in ``[-1, 1]``;
* an :class:`ExpertPolicy` -- a ``TensorDictModuleBase`` (``in_keys=[]``, ``out_keys=["action"]``) that owns one
  controller and the env it was built for, so that ``torchrl.collectors.Collector(env, policy)`` can roll it out.

The policy notices a new episode by the simulator handle's ``episode_index`` (it increments at every env reset)
and then calls ``controller.reset(sim, seed)`` with a seed derived from ``sim.episode_seed``; so a rollout is a
deterministic function of the env seed.

The simulator handle (``sim``) is what the env exposes for experts: ``.model``, ``.data`` (mujoco),
``.gym_env`` (the unwrapped gymnasium env), ``.episode_index`` (int, increments each reset) and
``.episode_seed`` (int or None). :func:`get_sim` finds it on a TorchRL env (through transforms).

Registry: ``register_expert("metaworld/reach-v3", factory)`` for one task, or a prefix ending with ``/`` such as
``register_expert("adroit/", factory)`` for a family. ``factory(task_name, env) -> Controller``. The longest
matching registration wins. :func:`make_expert` builds the policy, loading the built-in expert modules lazily.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded

__all__ = [
    "Controller",
    "ControllerFactory",
    "ExpertPolicy",
    "episode_controller_seed",
    "get_sim",
    "make_expert",
    "register_expert",
    "registered_experts",
]


class Controller(abc.ABC):
    """A privileged-state controller for one task (numpy in, numpy out; no torch needed).

    Subclasses implement :meth:`reset` and :meth:`act`. Optional: set ``extra_specs`` (``{name: shape}``) and
    override :meth:`extras` to export per-step diagnostics (e.g. a desired joint configuration ``q_des``); the
    policy writes them to ``("expert", name)`` in the rollout TensorDict, so they get stored with demos.
    """

    #: name -> per-step shape of extra float32 outputs written to ``("expert", name)``.
    extra_specs: ClassVar[dict[str, tuple[int, ...]]] = {}
    #: Episodes ``envs.demos.collect_demos`` may try per demo wanted before it gives up (its ``max_attempts``
    #: default): 3 suits experts that nearly always succeed; a less reliable one raises it.
    attempts_per_demo: ClassVar[int] = 3

    @abc.abstractmethod
    def reset(self, sim: Any, seed: int) -> None:
        """Start a new episode. ``sim`` already holds the episode's initial state; ``seed`` seeds any randomness."""

    @abc.abstractmethod
    def act(self, sim: Any) -> np.ndarray:
        """The action for the current simulator state: float32 ``[A]``, env-normalised, inside ``[-1, 1]``."""

    def extras(self) -> dict[str, np.ndarray]:
        """Per-step extra outputs of the last :meth:`act` call, matching ``extra_specs``."""
        return {}


ControllerFactory = Callable[[str, Any], Controller]
_REGISTRY: dict[str, ControllerFactory] = {}


def register_expert(task_prefix_or_name: str, factory: ControllerFactory) -> None:
    """Register ``factory(task_name, env) -> Controller`` for a task name or a family prefix ending in ``/``.

    Re-registering the same key replaces the factory (so module reloads are harmless).
    """
    if not isinstance(task_prefix_or_name, str) or not task_prefix_or_name:
        raise ValueError(f"task_prefix_or_name must be a non-empty string, got {task_prefix_or_name!r}")
    if not callable(factory):
        raise TypeError(f"factory for {task_prefix_or_name!r} must be callable, got {type(factory).__name__}")
    _REGISTRY[task_prefix_or_name] = factory


def registered_experts() -> list[str]:
    """Every registered task name or family prefix (built-in expert modules loaded first), sorted."""
    _load_builtin_experts()
    return sorted(_REGISTRY)


def _lookup(task_name: str) -> ControllerFactory | None:
    if task_name in _REGISTRY:
        return _REGISTRY[task_name]
    prefixes = [k for k in _REGISTRY if k.endswith("/") and task_name.startswith(k)]
    return _REGISTRY[max(prefixes, key=len)] if prefixes else None


def _load_builtin_experts() -> None:
    # Imported lazily: the expert modules import the simulators, and the registry must not import them eagerly.
    importlib.import_module("envs.experts")._load_builtin_experts()


def get_sim(env: Any) -> Any:
    """The privileged simulator handle of a TorchRL env (``envs.get_sim``: looks through ``TransformedEnv``).

    Accepts a handle itself (anything with ``episode_index`` and ``data``) and returns it unchanged.
    """
    if hasattr(env, "episode_index") and hasattr(env, "data"):
        return env
    # imported here: importing the experts must not import the simulators
    from envs.factory import get_sim as env_sim

    return env_sim(env)


def episode_controller_seed(sim: Any) -> int:
    """Deterministic controller seed for the current episode: ``episode_seed`` if set, else ``episode_index``.

    Mixed through a fixed integer hash so that neighbouring env seeds give unrelated controller streams.
    """
    base = getattr(sim, "episode_seed", None)
    if base is None:
        base = int(sim.episode_index)
    return int(np.random.SeedSequence([int(base), 0x5EED]).generate_state(1)[0])


class ExpertPolicy(TensorDictModuleBase):
    """TorchRL policy around a :class:`Controller` for the env it was built with.

    ``forward(td)`` writes ``action`` (float32 ``td.batch_size + [A]``, on ``td.device``) and the controller's
    extras. It reads nothing from ``td``: the state comes from the simulator. Works for batch-size-free
    tensordicts (a single env, ``batch_size=[]``) and for ``batch_size=[1]``; larger batches are rejected, since
    one policy drives one simulator.

    ``action_noise`` (std, in normalised action units) makes the env execute ``clip(a + noise)`` while the clean
    action ``a`` is written to ``("expert", "clean_action")``: demonstrations with execution noise (DART, Laskey
    et al. 2017) visit states off the expert's own path and record how the expert corrects from them, so a policy
    trained on the clean labels learns to recover. The noise is seeded per episode (a rollout stays a
    deterministic function of the env seed).

    The controller is stateful (a phase clock, a planner's warm start, the noise stream), so every ``forward``
    must be a step of the episode. ``spec`` (a ``Composite`` of every key ``forward`` writes) is what lets a
    TorchRL ``Collector`` skip the extra policy call it otherwise makes on the first reset's output to find the
    policy's output keys: that call advanced hammer's clock by one step in a collection's first episode only, so
    one process and ``W`` workers (``envs/parallel_demos.py``, no such call) recorded different first demos.
    """

    def __init__(self, controller: Controller, env: Any, action_dim: int | None = None, action_noise: float = 0.0):
        super().__init__()
        if not isinstance(controller, Controller):
            raise TypeError(f"controller must be an envs.experts.Controller, got {type(controller).__name__}")
        self.controller = controller
        # Not an nn.Module child: moving/saving the policy must not touch the env (and envs are nn.Modules).
        object.__setattr__(self, "env", env)
        self.in_keys = []
        if not action_noise >= 0:
            raise ValueError(f"action_noise must be >= 0, got {action_noise}")
        self.action_noise = float(action_noise)
        self.out_keys = ["action"] + [("expert", k) for k in controller.extra_specs]
        if self.action_noise:
            self.out_keys.append(("expert", "clean_action"))
        if action_dim is None:
            spec = getattr(env, "action_spec", None)
            action_dim = int(spec.shape[-1]) if spec is not None else None
        self.action_dim = action_dim
        self.spec = self.output_spec(controller, action_dim, self.action_noise) if action_dim is not None else None
        self._episode_index: int | None = None

    @staticmethod
    def output_spec(controller: Controller, action_dim: int, action_noise: float = 0.0) -> Composite:
        """What ``forward`` writes: ``action`` ``[A]`` in ``[-1, 1]``, ``("expert", name)`` per extra and, with
        execution noise, ``("expert", "clean_action")`` ``[A]`` (all float32, batch size ``()``)."""
        spec = Composite(action=Bounded(-1.0, 1.0, shape=(action_dim,), dtype=torch.float32), shape=())
        for name, shape in controller.extra_specs.items():
            spec[("expert", name)] = Unbounded(shape=shape, dtype=torch.float32)
        if action_noise:
            spec[("expert", "clean_action")] = Bounded(-1.0, 1.0, shape=(action_dim,), dtype=torch.float32)
        return spec

    @property
    def sim(self) -> Any:
        return get_sim(self.env)

    def reset_if_new_episode(self) -> Any:
        """Reset the controller if the simulator started a new episode since the last call; returns ``sim``."""
        sim = self.sim
        index = int(sim.episode_index)
        if index != self._episode_index:
            seed = episode_controller_seed(sim)
            self.controller.reset(sim, seed)
            self._noise_rng = np.random.default_rng([seed, 0xDA27])
            self._episode_index = index
        return sim

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        sim = self.reset_if_new_episode()
        action = np.asarray(self.controller.act(sim), dtype=np.float32)
        if action.ndim != 1 or (self.action_dim is not None and action.shape[0] != self.action_dim):
            raise ValueError(
                f"{type(self.controller).__name__}.act returned shape {action.shape}, expected ({self.action_dim},)"
            )
        if not np.all(np.isfinite(action)):
            raise ValueError(f"{type(self.controller).__name__}.act returned non-finite values: {action}")
        action = np.clip(action, -1.0, 1.0)
        batch = tuple(tensordict.batch_size)
        if int(np.prod(batch, dtype=np.int64)) != 1:
            raise ValueError(f"ExpertPolicy drives one simulator; got a tensordict with batch_size {batch}")
        device = tensordict.device
        if self.action_noise:
            tensordict.set(("expert", "clean_action"), torch.as_tensor(action, device=device).reshape(*batch, -1))
            noise = self.action_noise * self._noise_rng.standard_normal(action.shape)
            action = np.clip(action + noise, -1.0, 1.0)
            action = action.astype(np.float32)
        tensordict.set("action", torch.as_tensor(action, device=device).reshape(*batch, -1))
        extras = self.controller.extras()
        for name, shape in self.controller.extra_specs.items():
            if name not in extras:
                raise KeyError(f"{type(self.controller).__name__}.extras() lacks declared key {name!r}")
            value = torch.as_tensor(np.asarray(extras[name], dtype=np.float32), device=device)
            tensordict.set(("expert", name), value.reshape(*batch, *shape))
        return tensordict


def make_expert(task_name: str, env: Any, action_noise: float = 0.0) -> ExpertPolicy:
    """The expert policy for ``task_name`` driving ``env`` (an env from ``envs.make_env`` for that task), with
    optional execution noise (see :class:`ExpertPolicy`)."""
    _load_builtin_experts()
    factory = _lookup(task_name)
    if factory is None:
        raise KeyError(
            f"no expert registered for task {task_name!r}; experts exist for: {', '.join(sorted(_REGISTRY)) or 'none'}"
        )
    controller = factory(task_name, env)
    return ExpertPolicy(controller, env, action_noise=action_noise)
