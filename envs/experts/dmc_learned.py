"""State experts trained with TorchRL's SAC for the dm_control tasks without a closed-form controller.

``recipes/train_state_expert.py --task dmc/ball_in_cup-catch`` trains one (``torchrl.objectives.SACLoss`` on
TorchRL's ``DMControlEnv``) and caches the actor here; :class:`SACStateController` drives rl4d's ``DMCSim`` with
it. This module holds what both sides share, so that the expert and its trainer cannot drift apart:

* :class:`SACExpertConfig` -- the SAC hyper-parameters; its :meth:`~SACExpertConfig.fingerprint` (with the task)
  names the cache folder. :data:`EXPERT_CONFIGS` is the config each registered task's expert is trained with
  (the recipe's default for that ``--task``), so ``make_expert`` knows which folder to open;
* :func:`state_observation` -- the SAC's input, rebuilt from the privileged physics: dm_control's own
  ``task.get_observation(physics)`` entries, flattened in the recorded key order and cast to float32, exactly what
  ``DMControlEnv`` + ``DoubleToFloat`` + ``CatTensors(sort=False)`` gives the trainer (``tests/test_state_expert.py``
  checks equality on a reset and a few steps);
* :func:`build_sac_actor` -- the actor network (MLP -> ``NormalParamExtractor`` -> ``TanhNormal`` on ``[-1, 1]``);
* :func:`save_sac_expert` / :func:`load_sac_expert` (/ :func:`update_expert_report`) -- the cache folder ``<root>/<task>/<fingerprint>/`` with
  ``actor.pt`` (state dict) and ``metadata.json`` (task, config, fingerprint, observation keys, dims, SHA-256 of
  ``actor.pt``, the training report). Loading checks all of it; a missing folder says the exact training command,
  a damaged or mismatching one is one ``CacheError`` line (the recipes print it), never silently replaced.

The cache root is ``$RL4D_CACHE/experts`` (else ``~/.cache/rl4d/experts``), beside the demos.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import io
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from envs.cache_files import (
    METADATA_FILE,
    DamagedCacheError,
    MissingCacheFileError,
    cache_write,
    config_hash,
    publish_folder,
    read_metadata,
    remove_dead_temp_folders,
    temp_folder_for,
)
from envs.experts.base import Controller, get_sim, register_expert

__all__ = [
    "ACTOR_FILE",
    "DEFAULT_EXPERT_CACHE",
    "EXPERT_CONFIGS",
    "EXPERT_VERSION",
    "FORMAT_VERSION",
    "SACExpert",
    "SACExpertConfig",
    "SACStateController",
    "build_sac_actor",
    "expert_cache_dir",
    "expert_folder",
    "load_sac_expert",
    "save_sac_expert",
    "state_observation",
    "train_command",
    "update_expert_report",
]

FORMAT_VERSION = 1
ACTOR_FILE = "actor.pt"
DEFAULT_EXPERT_CACHE = "~/.cache/rl4d/experts"


@dataclasses.dataclass
class SACExpertConfig:
    """SAC hyper-parameters of one state expert (all of them change the trained weights: all are fingerprinted).

    One training iteration collects ``frames_per_batch`` env steps (one rl4d episode by default) and then runs
    ``frames_per_batch * utd_ratio`` gradient steps; the first ``random_frames`` steps act uniformly at random.
    """

    env_steps: int = 100_000
    """total environment steps (the collector's ``total_frames``)."""
    random_frames: int = 5_000
    """initial steps with uniformly random actions (a multiple of ``frames_per_batch``)."""
    frames_per_batch: int = 200
    utd_ratio: float = 1.0
    """gradient steps per collected env step."""
    batch_size: int = 256
    buffer_size: int = 1_000_000
    hidden: tuple[int, ...] = (256, 256)
    """hidden widths of the actor and of each Q network."""
    lr: float = 3e-4
    """Adam learning rate of actor, critics and the entropy temperature."""
    gamma: float = 0.99
    tau: float = 0.005
    """Polyak factor of the target critics (``SoftUpdate(tau=...)``)."""
    alpha_init: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.env_steps < 1 or self.frames_per_batch < 1 or self.batch_size < 1:
            raise ValueError(f"sac.env_steps, sac.frames_per_batch and sac.batch_size must be >= 1, got "
                             f"{self.env_steps}, {self.frames_per_batch}, {self.batch_size}")
        if self.random_frames < 0 or self.random_frames % self.frames_per_batch:
            raise ValueError(f"sac.random_frames must be a non-negative multiple of sac.frames_per_batch "
                             f"({self.frames_per_batch}), got {self.random_frames}")
        if self.random_frames >= self.env_steps:
            raise ValueError(f"sac.random_frames ({self.random_frames}) must be below sac.env_steps "
                             f"({self.env_steps}): nothing would be trained")
        if self.buffer_size < self.batch_size:
            raise ValueError(f"sac.buffer_size ({self.buffer_size}) must be >= sac.batch_size ({self.batch_size})")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"sac.hidden must name at least one positive width, got {self.hidden}")
        if not self.utd_ratio > 0 or not self.lr > 0 or not self.alpha_init > 0:
            raise ValueError("sac.utd_ratio, sac.lr and sac.alpha_init must be > 0")
        if not 0 < self.gamma < 1 or not 0 < self.tau <= 1:
            raise ValueError(f"need 0 < sac.gamma < 1 and 0 < sac.tau <= 1, got {self.gamma}, {self.tau}")

    def fingerprint(self, task: str) -> str:
        """16 hex digits naming the cache folder: a hash of the task, every field and the format version."""
        return config_hash({"task": task, "format_version": FORMAT_VERSION,
                            **{k: list(v) if isinstance(v, tuple) else v
                               for k, v in dataclasses.asdict(self).items()}})


#: The config each registered learned expert is trained with (``python recipes/train_state_expert.py --task T``
#: uses it as its defaults): ``make_expert`` opens exactly that cache folder.
EXPERT_CONFIGS: dict[str, SACExpertConfig] = {
    # 27.8k env steps (139 episodes): 100 % of 50 fresh episodes, 21 min beside two trainings (session 14; the 100k
    # steps first registered here were never needed: 10 of 10 periodic-evaluation catches at 20k already).
    "dmc/ball_in_cup-catch": SACExpertConfig(env_steps=27_800),
    "dmc/finger-turn_easy": SACExpertConfig(env_steps=300_000),
}

#: Part of the demo cache key (``envs/demos.py``): the config fingerprint, so retrained experts get new demos.
EXPERT_VERSION = {task: f"dmc-sac-1-{cfg.fingerprint(task)}" for task, cfg in EXPERT_CONFIGS.items()}


def train_command(task: str, cache_dir: str | os.PathLike | None = None) -> str:
    """The shell command that trains the registered expert of ``task`` into the cache."""
    extra = f" --cache_dir {cache_dir}" if cache_dir is not None else ""
    return f"python recipes/train_state_expert.py --task {task}{extra}"


def expert_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path:
    """The expert cache root: ``cache_dir``, else ``$RL4D_CACHE/experts``, else ``~/.cache/rl4d/experts``."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    if os.environ.get("RL4D_CACHE"):
        return Path(os.environ["RL4D_CACHE"]).expanduser() / "experts"
    return Path(DEFAULT_EXPERT_CACHE).expanduser()


def expert_folder(task: str, cfg: SACExpertConfig, cache_dir: str | os.PathLike | None = None) -> Path:
    """``<root>/<task>/<fingerprint>``: where the expert of ``task`` trained with ``cfg`` lives."""
    return expert_cache_dir(cache_dir) / task / cfg.fingerprint(task)


# ---------------------------------------------------------------------------------------------------- observation
def state_observation(physics: Any, task: Any, keys: Sequence[str]) -> np.ndarray:
    """The SAC input float32 ``[D]``: dm_control's ``task.get_observation(physics)`` entries ``keys`` (in that
    order), each flattened, cast float64 -> float32 as ``DoubleToFloat`` does."""
    obs = task.get_observation(physics)
    missing = [k for k in keys if k not in obs]
    if missing:
        raise KeyError(f"dm_control observation has no entries {missing}; it has {list(obs)}")
    return np.concatenate([np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in keys]).astype(np.float32)


# ---------------------------------------------------------------------------------------------------- networks
def build_sac_actor(obs_dim: int, action_dim: int, hidden: Sequence[int]):
    """TorchRL SAC actor reading ``observation`` ``[*, D]``, writing ``loc``/``scale`` and ``action`` ``[*, A]``
    (a ``TanhNormal`` on ``[-1, 1]``; under ``ExplorationType.DETERMINISTIC`` the action is ``tanh(loc)``)."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.data import Bounded
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

    net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * action_dim, num_cells=list(hidden), activation_class=nn.ReLU),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0"),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=Bounded(low=-1.0, high=1.0, shape=(action_dim,)),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=False,
    )


# ---------------------------------------------------------------------------------------------------- cache
@dataclasses.dataclass
class SACExpert:
    """A loaded (verified) expert: the actor in eval mode, and the folder's metadata."""

    actor: Any
    metadata: dict
    path: Path

    @property
    def obs_keys(self) -> list[str]:
        return list(self.metadata["obs_keys"])


def _sha256(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def save_sac_expert(task: str, cfg: SACExpertConfig, actor: nn.Module, obs_keys: Sequence[str], obs_dim: int,
                    action_dim: int, report: dict, cache_dir: str | os.PathLike | None = None) -> Path:
    """Write ``actor``'s weights and the metadata into a temp folder and rename it to :func:`expert_folder`
    (an existing folder there is replaced: the recipe only calls this on ``--rebuild`` or when none exists)."""
    target = expert_folder(task, cfg, cache_dir)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temp_folders(target.parent)
    buffer = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in actor.state_dict().items()}, buffer)
    blob = buffer.getvalue()
    metadata = {
        "format_version": FORMAT_VERSION,
        "task": task,
        "fingerprint": cfg.fingerprint(task),
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()},
        "obs_keys": list(obs_keys),
        "obs_dim": int(obs_dim),
        "action_dim": int(action_dim),
        "actor_sha256": _sha256(blob),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "report": report,
    }
    tmp = temp_folder_for(target)
    with cache_write(tmp, "expert", target):
        tmp.mkdir(parents=True)
        (tmp / ACTOR_FILE).write_bytes(blob)
        publish_folder(tmp, target, metadata, lambda p: load_sac_expert(task, cfg, cache_dir))
    return target


def load_sac_expert(task: str, cfg: SACExpertConfig, cache_dir: str | os.PathLike | None = None) -> SACExpert:
    """Open and verify the expert of ``task`` trained with ``cfg``.

    No folder: ``MissingCacheFileError`` with the training command. Unreadable or other-format metadata, a
    metadata task/config that is not this one, an ``actor.pt`` whose SHA-256 differs or whose tensors do not fit
    the network: ``DamagedCacheError`` naming the file and how to retrain.
    """
    path = expert_folder(task, cfg, cache_dir)
    rebuild = f"{train_command(task, cache_dir)} --rebuild True"
    if not path.is_dir():
        raise MissingCacheFileError(
            f"no trained state expert for {task} with this config (expected {path}); train it first: "
            f"{train_command(task, cache_dir)}"
        )
    hint = f"retrain it with: {rebuild} (or delete {path})"
    metadata, _ = read_metadata(path, "expert", hint, FORMAT_VERSION,
                                lambda m: (m["task"], m["config"], m["obs_keys"], int(m["obs_dim"]),
                                           int(m["action_dim"]), m["actor_sha256"]))
    fingerprint = cfg.fingerprint(task)
    if metadata["task"] != task or metadata.get("fingerprint") != fingerprint:
        raise DamagedCacheError(
            f"expert metadata {path / 'metadata.json'} is for task {metadata['task']!r} with fingerprint "
            f"{metadata.get('fingerprint')!r}, not {task!r} / {fingerprint!r} (a copied or edited folder); {hint}"
        )
    try:
        recorded = SACExpertConfig(**{k: tuple(v) if k == "hidden" else v for k, v in metadata["config"].items()})
    except (TypeError, ValueError) as err:
        raise DamagedCacheError(f"expert metadata {path / METADATA_FILE}: config unreadable ({err}); {hint}") from err
    if recorded != cfg:
        raise DamagedCacheError(f"expert metadata {path / METADATA_FILE}: its config differs from the one its "
                                f"folder name says ({recorded} vs {cfg}); {hint}")
    actor_file = path / ACTOR_FILE
    if not actor_file.is_file():
        raise MissingCacheFileError(f"expert weights {actor_file} are missing; {hint}")
    blob = actor_file.read_bytes()
    if _sha256(blob) != metadata["actor_sha256"]:
        raise DamagedCacheError(f"expert weights {actor_file} do not match the SHA-256 in {path / 'metadata.json'} "
                                f"(truncated or garbled); {hint}")
    actor = build_sac_actor(metadata["obs_dim"], metadata["action_dim"], cfg.hidden)
    try:
        state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
        actor.load_state_dict(state, strict=True)
    except Exception as err:  # any failure to read the weights is a damaged file
        raise DamagedCacheError(f"expert weights {actor_file} cannot be loaded into the actor ({err}); "
                                f"{hint}") from err
    return SACExpert(actor.eval(), metadata, path)


def update_expert_report(task: str, cfg: SACExpertConfig, report: dict,
                         cache_dir: str | os.PathLike | None = None) -> None:
    """Replace the ``report`` of a cached (verified) expert's metadata, atomically (e.g. with the final evaluation
    added after the weights were cached)."""
    expert = load_sac_expert(task, cfg, cache_dir)
    meta_file = expert.path / METADATA_FILE
    tmp = meta_file.with_name(f".{METADATA_FILE}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({**expert.metadata, "report": report}, indent=1))
    os.replace(tmp, meta_file)


# ---------------------------------------------------------------------------------------------------- controller
class SACStateController(Controller):
    """Acts with a cached SAC actor's deterministic action ``tanh(loc)`` on :func:`state_observation` of the
    ``DMCSim`` (``sim.physics``, ``sim.dm_env.task``). No randomness: ``seed`` is unused."""

    #: SAC experts succeed less reliably than the scripted ones: let demo collection try more episodes.
    attempts_per_demo = 5

    def __init__(self, expert: SACExpert):
        self.expert = expert
        self.keys = expert.obs_keys
        self.action_dim = int(expert.metadata["action_dim"])

    def reset(self, sim: Any, seed: int) -> None:
        pass

    @torch.no_grad()
    def act(self, sim: Any) -> np.ndarray:
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        obs = torch.from_numpy(state_observation(sim.physics, sim.dm_env.task, self.keys))
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.expert.actor(TensorDict({"observation": obs}, batch_size=[]))
        return out["action"].numpy().astype(np.float32)


def _learned(task_name: str, env: Any) -> SACStateController:
    get_sim(env)  # a clear error for an env without a simulator, before the (possibly slow) load
    return SACStateController(load_sac_expert(task_name, EXPERT_CONFIGS[task_name]))


for _task in EXPERT_CONFIGS:
    register_expert(_task, _learned)
