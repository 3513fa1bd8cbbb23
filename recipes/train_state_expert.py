"""Train a state-based expert for one dm_control task with TorchRL's SAC, and cache it for ``make_expert``.

    python recipes/train_state_expert.py --task dmc/ball_in_cup-catch          # the registered expert's config
    python recipes/train_state_expert.py --task dmc/finger-turn_easy --sac.env_steps 50000 --sac.seed 1
    python recipes/train_state_expert.py --task dmc/ball_in_cup-catch --rebuild True   # replace a cached one

Data flow::

    DMControlEnv(domain, task) -> StepCounter(rl4d episode length) -> DoubleToFloat -> CatTensors("observation")
        --Collector(actor; random actions for sac.random_frames)--> ReplayBuffer(LazyTensorStorage)
        --SACLoss (2 Q nets, auto entropy) + Adam + SoftUpdate--> actor
        --every eval_every steps: deterministic actor on fresh episodes, success = reward >= success_reward at the
          episode's last step (envs/dmc_tasks.py)
        --> <cache>/experts/<task>/<fingerprint>/{actor.pt, metadata.json} (envs/experts/dmc_learned.py)
        --final report: the cached expert's controller on rl4d's own env (make_env), ``final_episodes`` fresh
          episodes from ``final_seed`` (the protocol of recipes/eval_expert.py), plus the training wall time

The defaults of ``--task T`` are the config T's registered expert is trained with (``EXPERT_CONFIGS``), so the
command without other flags writes the folder ``make_expert`` opens. A cached expert with the same fingerprint is
reused (its report printed); a damaged one is one error line, replaced only with ``--rebuild True``.
``--time_limit_s``, Ctrl-C or SIGTERM stop training at the end of the current batch and cache the expert under the
config of the steps actually trained (``sac.env_steps`` = steps done: the same computation as a run configured that
way), so it never claims more (a second Ctrl-C aborts). The expert is cached before the final report runs; a cached
expert without one gets it when the command is run again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from agents.training.user_errors import ConfigError
from envs.experts.dmc_learned import EXPERT_CONFIGS, SACExpertConfig

_RUNTIME = {"fingerprint": False}


@dataclass
class TrainStateExpertConfig:
    """One SAC state-expert run: the task and ``sac`` (fingerprinted: they name the cache folder) and runtime
    settings that do not change the trained weights."""

    task: str = "dmc/ball_in_cup-catch"
    """a registered dm_control task (``envs.list_tasks("dmc")``)."""
    sac: SACExpertConfig = field(default_factory=SACExpertConfig)
    eval_every: int = field(default=10_000, metadata=_RUNTIME)
    """env steps between evaluations of the deterministic policy; 0 = none during training."""
    eval_episodes: int = field(default=10, metadata=_RUNTIME)
    """fresh episodes per periodic evaluation."""
    final_episodes: int = field(default=50, metadata=_RUNTIME)
    """fresh episodes of the final report (0 skips it)."""
    final_seed: int = field(default=1000, metadata=_RUNTIME)
    """episode-seed generator of the final report (``recipes/eval_expert.py --seed``)."""
    cache_dir: str | None = field(default=None, metadata=_RUNTIME)
    """expert cache root; None = $RL4D_CACHE/experts or ~/.cache/rl4d/experts."""
    rebuild: bool = field(default=False, metadata=_RUNTIME)
    """train again and replace a cached expert with the same fingerprint (e.g. one reported as damaged)."""
    time_limit_s: float | None = field(default=None, metadata=_RUNTIME)
    """stop training after this many seconds (cached under the steps actually trained); None = no limit."""
    num_threads: int | None = field(default=1, metadata=_RUNTIME)
    """torch intra-op threads (1 suits these small nets on a few shared cores); None = torch's default."""
    progress_bar: bool = field(default=True, metadata=_RUNTIME)

    def __post_init__(self) -> None:
        if self.eval_every < 0 or self.eval_episodes < 1 or self.final_episodes < 0:
            raise ValueError(f"need eval_every >= 0, eval_episodes >= 1, final_episodes >= 0; got "
                             f"{self.eval_every}, {self.eval_episodes}, {self.final_episodes}")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise ValueError(f"time_limit_s must be > 0 or None, got {self.time_limit_s}")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(f"num_threads must be >= 1 or None, got {self.num_threads}")


def registered_defaults(task: str) -> TrainStateExpertConfig:
    """The recipe's defaults for ``task``: its registered expert's SAC config (plain defaults for other tasks)."""
    sac = EXPERT_CONFIGS.get(task)
    return TrainStateExpertConfig(task=task, sac=dataclasses.replace(sac) if sac else SACExpertConfig())


def _task_flag(argv: list[str]) -> str:
    """The value of ``--task`` in ``argv`` (the class default when absent)."""
    for i, arg in enumerate(argv):
        if arg == "--task" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--task="):
            return arg.split("=", 1)[1]
    return TrainStateExpertConfig.task


def parse(argv: list[str] | None = None) -> TrainStateExpertConfig:
    from agents.training import parse_config

    argv = list(sys.argv[1:] if argv is None else argv)
    task = _task_flag(argv)
    return parse_config(TrainStateExpertConfig, {"registered": lambda: registered_defaults(task)}, argv,
                        default_preset="registered",
                        description="Defaults: the config of --task's registered expert (EXPERT_CONFIGS); other "
                                    "flags override it, and change the cache folder's fingerprint.")


# ------------------------------------------------------------------------------------------------------- env, nets
def make_sac_env(task: str, seed: int):
    """``(env, obs_keys)``: TorchRL's ``DMControlEnv`` for ``task`` truncated at rl4d's episode length, float32,
    with dm_control's observation entries concatenated (in their own order) into ``observation`` ``[D]``."""
    from torchrl.envs import CatTensors, Compose, DoubleToFloat, StepCounter, TransformedEnv
    from torchrl.envs.libs.dm_control import DMControlEnv

    from envs.dmc_tasks import dmc_task

    entry = dmc_task(task)
    base = DMControlEnv(entry.domain, entry.task)
    space = base.action_spec.space
    if not (torch.all(space.low == -1) and torch.all(space.high == 1)):
        raise ConfigError(f"{task}: actions are not in [-1, 1] (low {space.low}, high {space.high}); the SAC "
                          "expert's tanh actions assume they are")
    obs_keys = list(base.observation_spec.keys())
    env = TransformedEnv(base, Compose(
        StepCounter(max_steps=entry.max_episode_steps),
        DoubleToFloat(),
        CatTensors(in_keys=obs_keys, out_key="observation", del_keys=False, sort=False),
    ))
    env.set_seed(seed)
    return env, obs_keys


def make_qvalue(obs_dim: int, action_dim: int, hidden: tuple[int, ...]):
    """Q network ``(observation [*, D], action [*, A]) -> state_action_value [*, 1]``."""
    from torch import nn
    from torchrl.modules import MLP, ValueOperator

    return ValueOperator(MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(hidden),
                             activation_class=nn.ReLU), in_keys=["observation", "action"])


# ------------------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate_policy(actor, env, episodes: int, max_steps: int, success_reward: float) -> dict[str, float]:
    """Deterministic ``actor`` on ``episodes`` fresh episodes of ``env``: success rate (reward >= success_reward
    at the last step) and mean return."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    finals, returns = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            reward = rollout["next", "reward"].reshape(-1)
            finals.append(bool(reward[-1] >= success_reward))
            returns.append(float(reward.sum()))
    return {"success_rate": 100.0 * sum(finals) / len(finals), "mean_return": float(np.mean(returns))}


def final_report(task: str, controller, episodes: int, seed: int) -> dict[str, Any]:
    """``controller`` on rl4d's own env (state only) through a ``Collector``, as ``recipes/eval_expert.py``:
    success at each episode's last step over ``episodes`` fresh episodes from ``seed``."""
    from torchrl.collectors import Collector

    from envs import make_env
    from envs.experts import ExpertPolicy

    env = make_env(task, observations=("agent_pos",), seed=seed)
    steps = env.task.max_episode_steps
    policy = ExpertPolicy(controller, env)
    collector = Collector(env, policy, frames_per_batch=steps, total_frames=steps * episodes,
                          auto_register_policy_transforms=False)
    finals = []
    t0 = time.perf_counter()
    try:
        for batch in collector:
            finals.append(bool(batch["next", "success"].reshape(-1)[-1]))
    finally:
        collector.shutdown()
        env.close()
    return {"final_success_rate": 100.0 * sum(finals) / len(finals), "final_successes": sum(finals),
            "final_episodes": len(finals), "final_seed": seed, "final_eval_s": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------------------------- training
@contextlib.contextmanager
def stop_requests() -> Iterator[dict[str, str]]:
    """While inside: the first SIGINT (Ctrl-C) or SIGTERM sets ``requests["signal"]`` instead of stopping the
    process, so the training loop can finish its batch and cache what it trained; a second one stops as usual."""
    requests: dict[str, str] = {}
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, frame):
        if requests:  # the second request: restore and stop now
            for sig, old in previous.items():
                signal.signal(sig, old)
            raise KeyboardInterrupt
        requests["signal"] = signal.Signals(signum).name

    installed = False
    try:
        for sig in previous:
            signal.signal(sig, handler)
        installed = True
    except ValueError:  # not the main thread: no signal handling, the loop runs as usual
        pass
    try:
        yield requests
    finally:
        if installed:
            for sig, old in previous.items():
                signal.signal(sig, old)


def train(cfg: TrainStateExpertConfig) -> tuple[Any, list[str], int, int, dict[str, Any]]:
    """SAC on the state env; returns ``(actor, obs_keys, obs_dim, action_dim, report)`` where ``report`` holds the
    env and gradient steps done, the training wall time and the periodic evaluations."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.objectives import SACLoss, SoftUpdate
    from tqdm import tqdm

    from envs.dmc_tasks import dmc_task
    from envs.experts.dmc_learned import build_sac_actor

    sac, entry = cfg.sac, dmc_task(cfg.task)
    torch.manual_seed(sac.seed)
    np.random.seed(sac.seed)
    env, obs_keys = make_sac_env(cfg.task, sac.seed)
    eval_env, _ = make_sac_env(cfg.task, sac.seed + 10_000)  # its own episode stream: always fresh episodes
    obs_dim = int(env.observation_spec["observation"].shape[-1])
    action_dim = int(env.action_spec.shape[-1])
    actor = build_sac_actor(obs_dim, action_dim, sac.hidden)
    loss = SACLoss(actor, make_qvalue(obs_dim, action_dim, sac.hidden), num_qvalue_nets=2, loss_function="l2",
                   alpha_init=sac.alpha_init, delay_actor=False, delay_qvalue=True)
    loss.make_value_estimator(gamma=sac.gamma)
    target_update = SoftUpdate(loss, tau=sac.tau)
    optimizer = torch.optim.Adam([
        {"params": list(loss.actor_network_params.flatten_keys().values())},
        {"params": list(loss.qvalue_network_params.flatten_keys().values())},
        {"params": [loss.log_alpha]},
    ], lr=sac.lr)
    buffer = ReplayBuffer(storage=LazyTensorStorage(min(sac.buffer_size, sac.env_steps)), batch_size=sac.batch_size)
    collector = Collector(env, actor, frames_per_batch=sac.frames_per_batch, total_frames=sac.env_steps,
                          init_random_frames=sac.random_frames, auto_register_policy_transforms=False)
    updates_per_batch = max(1, round(sac.frames_per_batch * sac.utd_ratio))
    frames, grad_steps, evals, last = 0, 0, [], {}
    bar = tqdm(total=sac.env_steps, desc=f"SAC {cfg.task}", disable=not cfg.progress_bar, mininterval=5.0)
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        stop = stack.enter_context(stop_requests())
        stack.callback(_close, bar, collector, env, eval_env)
        for batch in collector:
            buffer.extend(batch.reshape(-1))
            frames += batch.numel()
            if frames > sac.random_frames:
                for _ in range(updates_per_batch):
                    losses = loss(buffer.sample())
                    total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
                    optimizer.zero_grad(set_to_none=True)
                    total.backward()
                    optimizer.step()
                    target_update.step()
                    grad_steps += 1
                last = {"q_loss": f"{losses['loss_qvalue'].item():.3f}", "alpha": f"{losses['alpha'].item():.3f}"}
            if cfg.eval_every and frames // cfg.eval_every > (frames - batch.numel()) // cfg.eval_every:
                result = evaluate_policy(actor, eval_env, cfg.eval_episodes, entry.max_episode_steps,
                                         entry.success_reward)
                evals.append({"env_steps": frames, "wall_s": round(time.perf_counter() - t0, 1), **result})
                last["success"] = f"{result['success_rate']:.0f}%"
                bar.write(f"[rl4d] {frames} steps: success {result['success_rate']:.0f}% over {cfg.eval_episodes} "
                          f"fresh episodes, return {result['mean_return']:.1f}")
            bar.update(batch.numel())
            bar.set_postfix(last)
            timed_out = cfg.time_limit_s is not None and time.perf_counter() - t0 > cfg.time_limit_s
            if (timed_out or stop) and frames < sac.env_steps:
                why = stop.get("signal") or f"time limit {cfg.time_limit_s:.0f} s"
                bar.write(f"[rl4d] {why}: training stops after {frames} env steps")
                break
    report = {"env_steps": frames, "gradient_steps": grad_steps, "train_wall_s": round(time.perf_counter() - t0, 1),
              "evals": evals}
    return actor.eval(), obs_keys, obs_dim, action_dim, report


def _close(bar, collector, *envs) -> None:
    bar.close()
    collector.shutdown()
    for env in envs:
        env.close()


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from envs.experts.dmc_learned import (
        SACStateController,
        expert_folder,
        load_sac_expert,
        save_sac_expert,
        update_expert_report,
    )
    from envs.tasks import get_task

    cfg = parse(argv)
    if get_task(cfg.task).suite != "dmc":  # UnknownTaskError (one line) for a name the registry lacks
        raise ConfigError(f"state experts are trained on dm_control tasks (dmc/...) only, got {cfg.task!r}")
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    sac = cfg.sac
    folder = expert_folder(cfg.task, sac, cfg.cache_dir)
    if folder.exists() and not cfg.rebuild:
        expert = load_sac_expert(cfg.task, sac, cfg.cache_dir)  # damaged: one error line, no retraining
        print(f"[rl4d] cached expert {folder} reused (--rebuild True trains it again)")
        report = expert.metadata["report"]
    else:
        actor, obs_keys, obs_dim, action_dim, report = train(cfg)
        if report["env_steps"] < sac.env_steps:  # stopped early: name the folder after what was trained
            if report["env_steps"] <= sac.random_frames:
                raise ConfigError(f"training stopped after {report['env_steps']} env steps, before any gradient "
                                  f"step (sac.random_frames = {sac.random_frames}); nothing was cached")
            sac = dataclasses.replace(sac, env_steps=report["env_steps"])
            print(f"[rl4d] caching the expert as trained: --sac.env_steps {sac.env_steps}")
        folder = save_sac_expert(cfg.task, sac, actor, obs_keys, obs_dim, action_dim, report, cfg.cache_dir)
        expert = load_sac_expert(cfg.task, sac, cfg.cache_dir)  # what was written reads back and verifies
    if cfg.final_episodes and "final_success_rate" not in report:
        report = {**report, **final_report(cfg.task, SACStateController(expert), cfg.final_episodes,
                                           cfg.final_seed)}
        update_expert_report(cfg.task, sac, report, cfg.cache_dir)
    _print_report(cfg.task, report, folder)
    return report


def _print_report(task: str, report: dict[str, Any], folder) -> None:
    rate = report.get("final_success_rate")
    final = (f"success {rate:.1f}% ({report['final_successes']}/{report['final_episodes']} fresh episodes from seed "
             f"{report['final_seed']})" if rate is not None else "no final evaluation")
    print(f"[rl4d] {task}: {final}; {report['env_steps']} env steps, {report['gradient_steps']} gradient steps, "
          f"training {report['train_wall_s']:.0f} s ({report['train_wall_s'] / 60:.1f} min); expert in {folder}")


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors (unknown task, damaged cache): one line on stderr, exit status 2
