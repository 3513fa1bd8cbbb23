"""One imitation-learning run, shared by every recipe: demos -> agent -> windows -> trainer -> Collector evaluation.

The data flows one way::

    expert + make_env --collect_demos--> DemoDataset (cached on disk)
        --WindowSampler--> batches [B] --Trainer(loss)--> weights + EMA + checkpoints
        --Evaluator(Collector over make_env copies, RecedingHorizonPolicy)--> evals.jsonl, videos, results table

An agent module defines its run config (an :class:`ImitationConfig` subclass with a ``model`` field) and a
builder ``(cfg, shapes, action_dim, ...) -> AgentParts``, registered in ``agents/registry.py``; a recipe adds its
presets per suite and calls ``agents.recipe_runner.run_agent_recipe``, which resolves the config and calls
:func:`run_imitation`.

Under ``torchrun --nproc_per_node N recipes/<recipe>.py ...`` every rank runs this same function
(``agents/training/distributed.py``): rank 0 claims the run dir and collects (caches) the demos first, each rank
builds only its share of every global batch, all ranks evaluate their share of the episodes, and only rank 0 writes
pictures, logs and results (``docs/scaling.md``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.agent_parts import AgentParts
from agents.training.config import ExperimentConfig
from agents.training.run_dir import claim_run_dir

if TYPE_CHECKING:  # imported where a run starts: the configs (and a recipe's --help) stay torch-free
    import torch

__all__ = [
    "DataConfig", "ImitationConfig", "env_kwargs", "qualify_task", "replace_model", "resolve_run",
    "run_imitation", "training_demos",
]


@dataclass
class DataConfig:
    """Which demonstrations and observations a run uses. Changing any of these changes the demo cache key."""

    num_demos: int = 10
    """expert episodes kept (DP3/DP4 use 10)."""
    demo_seed: int = 0
    """seed of the demonstration episodes (the same for every agent and training seed, so all see the same data)."""
    image_size: tuple[int, int] = (84, 84)
    num_points: int = 512
    cameras: tuple[str, ...] | None = None
    """camera names; None = the task's default camera."""
    min_success_steps: int = 5
    """keep an expert episode only if success holds this many consecutive steps."""
    stop_after_success: bool = False
    """end stored episodes once success has held (MetaWorld's scripted policies sometimes undo a success)."""
    action_noise: float | None = None
    """std of Gaussian noise added to the expert's executed actions while collecting (DART): the demos then show
    the expert correcting from perturbed states; the stored labels stay the expert's clean actions. None = the
    expert's recommended std (``envs.demos.default_action_noise``: 0.05 for Adroit hammer and door, else 0),
    filled in by ``resolve_run`` so the saved config holds the number."""
    max_attempts: int | None = field(default=None, metadata={"fingerprint": False})
    """expert episodes tried before demo collection gives up; None = the expert's ``attempts_per_demo`` x
    ``num_demos``. It bounds the search only (the kept episodes are the first successes either way)."""
    rebuild: bool = field(default=False, metadata={"fingerprint": False})
    """collect the demos again, replacing a cached copy (e.g. one reported as damaged)."""
    num_workers: int = field(default=1, metadata={"fingerprint": False})
    """worker processes collecting expert demos at once (one per core); the demos are the same bytes whatever
    the count (``envs/parallel_demos.py``), so it is not part of the demo cache key."""
    source: str = "expert"
    """where the demos come from: ``expert`` (the task's rl4d expert, collected and cached), ``zarr:PATH`` (a DP3 /
    Diffusion Policy zarr replay buffer, ``envs/zarr_demos.py``) or ``lerobot:PATH`` (a LeRobot v2 dataset folder,
    ``envs/lerobot_demos.py``), imported once; num_demos, demo_seed and action_noise then do not apply, and the
    point count and image size must match the file."""

    def __post_init__(self) -> None:
        self.image_size = tuple(int(s) for s in self.image_size)
        if self.cameras is not None:
            self.cameras = tuple(self.cameras)
        if self.num_demos < 1:
            raise ValueError(f"data.num_demos must be >= 1, got {self.num_demos}")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise ValueError(f"data.image_size must be (H, W) with both >= 8, got {self.image_size}")
        if self.num_points < 1:
            raise ValueError(f"data.num_points must be >= 1, got {self.num_points}")
        if self.action_noise is not None and not self.action_noise >= 0:
            raise ValueError(f"data.action_noise must be >= 0, got {self.action_noise}")
        from envs.demo_sources import parse_source

        parse_source(self.source)  # ValueError for anything but expert / kind:PATH (the file is read at run time)
        if self.num_workers < 1:
            raise ValueError(f"data.num_workers must be >= 1, got {self.num_workers}")
        if self.max_attempts is not None and self.max_attempts < self.num_demos:
            raise ValueError(f"data.max_attempts ({self.max_attempts}) must be >= data.num_demos ({self.num_demos})")


@dataclass
class ImitationConfig(ExperimentConfig):
    """Base of every imitation recipe config; subclasses add a ``model`` field with the agent's config."""

    run_dir: str = field(default="auto", metadata={"fingerprint": False})
    """output folder; ``auto`` = ``runs/<agent>/<task>/seed<S>``."""
    data: DataConfig = field(default_factory=DataConfig)


def qualify_task(task: str, suite: str) -> str:
    """``"door"`` -> ``"adroit/door"`` for recipes that take a bare task name; qualified names pass through."""
    return task if "/" in task else f"{suite}/{task}"


def with_default_action_noise(cfg: ImitationConfig) -> ImitationConfig:
    """``cfg`` with ``data.action_noise=None`` replaced by the task expert's recommended DART std."""
    if cfg.data.action_noise is not None:
        return cfg
    from envs.demos import default_action_noise

    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, action_noise=default_action_noise(cfg.task)))


def resolve_run(cfg: ImitationConfig, suite: str) -> ImitationConfig:
    """Qualify a bare task name with ``suite``, fill in the task's default demo noise (``data.action_noise=None``)
    and turn ``run_dir="auto"`` into ``runs/<agent>/<task>/seed<S>``."""
    cfg = with_default_action_noise(dataclasses.replace(cfg, task=qualify_task(cfg.task, suite)))
    if cfg.run_dir == "auto":
        task = cfg.task.replace("/", "_")
        cfg = dataclasses.replace(cfg, run_dir=f"runs/{cfg.agent}/{task}/seed{cfg.train.seed}")
    return cfg


def _env_observations(keys: Sequence[str], with_pixels: bool) -> tuple[str, ...]:
    wanted = list(dict.fromkeys(keys))
    if with_pixels:  # evaluation videos: the policy's view, and its camera to re-render it at eval.video_size
        wanted += [k for k in ("pixels", "intrinsics", "extrinsics") if k not in wanted]
    return tuple(wanted)


def env_kwargs(cfg: ImitationConfig, observations: Sequence[str]) -> dict[str, Any]:
    """``make_env`` keyword arguments for a run's data settings and the given observation keys."""
    kwargs: dict[str, Any] = {
        "image_size": cfg.data.image_size, "num_points": cfg.data.num_points, "observations": tuple(observations),
    }
    if cfg.data.cameras is not None:
        kwargs["cameras"] = list(cfg.data.cameras) if len(cfg.data.cameras) > 1 else cfg.data.cameras[0]
    return kwargs


class EvaluationWithPictures:
    """``evaluate(model, step=...)`` for the trainer: the evaluator, then the run's pictures at that step.

    Refreshes ``<run_dir>/curves.png`` (``agents.run_curves``) with the evaluations so far and calls ``hook(step=...)``
    (e.g. DP4's world-model preview). A picture that fails to draw is a warning, never the end of a run.
    """

    def __init__(self, evaluator: Callable[..., dict], run_dir: Path, title: str = "",
                 hook: Callable[..., Any] | None = None) -> None:
        self.evaluator, self.run_dir, self.title, self.hook = evaluator, Path(run_dir), title, hook

    def __call__(self, model: torch.nn.Module, step: int | None = None) -> dict[str, Any]:
        import warnings

        from agents.evaluation import _read_evals
        from agents.run_curves import save_run_curves
        from agents.training import distributed

        result = self.evaluator(model, step=step)
        if not distributed.is_main():  # every rank evaluates its share; rank 0 draws
            return result
        try:
            earlier = _read_evals(self.run_dir) if (self.run_dir / "evals.jsonl").exists() else []
            by_step = {int(e["step"]): e for e in earlier}
            if step is not None:
                by_step[int(step)] = {"step": int(step), **result}
            save_run_curves(self.run_dir, [by_step[s] for s in sorted(by_step)], title=self.title)
            if self.hook is not None:
                self.hook(step=step)
        except Exception as err:  # noqa: BLE001 (pictures are for people; a failed one must not cost the run)
            warnings.warn(f"could not draw the run's pictures at step {step}: {type(err).__name__}: {err}",
                          stacklevel=2)
        return result


def _imported_demos(cfg: ImitationConfig, data_keys: Sequence[str]):
    """``--data.source kind:PATH``: the imported demos, checked against what the run's env will evaluate with."""
    from agents.training.user_errors import ConfigError, MissingInputError
    from envs import make_env
    from envs.imported_demos import import_demos
    from envs.tasks import get_task

    try:
        demos = import_demos(cfg.data.source, cfg.task, required=tuple(data_keys),
                             max_episode_steps=get_task(cfg.task).max_episode_steps)
    except FileNotFoundError as err:
        raise MissingInputError(f"data.source: {err}") from err
    except (KeyError, ValueError) as err:
        raise ConfigError(f"data.source: {err.args[0] if err.args else err}") from err
    env = make_env(cfg.task, **env_kwargs(cfg, _env_observations(data_keys, with_pixels=False)))
    try:
        spec = env.observation_spec
        for key in data_keys:
            have, want = tuple(demos.data[key].shape[1:]), tuple(spec[key].shape)
            if have != want:
                raise ConfigError(f"data.source: {key!r} is {have} per frame in {cfg.data.source}, but the run's env "
                                 f"gives {want} (match --data.num_points / --data.image_size to the file)")
        action_dim = int(env.action_spec.shape[-1])
    finally:
        env.close()
    if int(demos.data["action"].shape[-1]) != action_dim:
        raise ConfigError(f"data.source: actions are {int(demos.data['action'].shape[-1])}-D in {cfg.data.source}, "
                         f"{cfg.task} takes {action_dim}-D actions")
    return demos


def run_imitation(
    cfg: ImitationConfig,
    build_agent: Callable[[Any, dict[str, tuple[int, ...]], int], AgentParts],
    data_keys: Sequence[str],
) -> dict[str, Any]:
    """Run one full experiment and return its summary (also written to ``<run_dir>/results.{json,md}``).

    The task and device are checked and the run dir claimed (locked; a non-empty one refused unless resuming or
    overwriting; a resume's checkpoint checked) before anything is written (``agents.training.run_dir``).

    Args:
        cfg: the resolved config (saved with every checkpoint by the trainer).
        build_agent: ``(cfg.model, {key: per-step shape}, action_dim) -> AgentParts``.
        data_keys: observation keys recorded in the demos (everything the agent or its world model reads);
            the model's ``clock_key`` (DP3/DP4 with the episode clock on) is added to them.
    """
    import contextlib

    from agents.training import distributed
    from agents.training.trainer import resolve_device
    from envs.tasks import get_task

    get_task(cfg.task)  # an unknown task is a one-line error before any folder is made
    distributed.init_distributed(resolve_device(cfg.train.device), cfg.train.dist_timeout_s)  # torchrun only
    distributed.rank_share(cfg.train.batch_size)  # a global batch the ranks cannot split is refused here
    claim = (claim_run_dir(cfg.run_dir, agent=cfg.agent, config=cfg, resume=cfg.train.resume,
                           overwrite=cfg.train.overwrite) if distributed.is_main() else contextlib.nullcontext())
    with claim:
        return _run_claimed(cfg, build_agent, data_keys)


def training_demos(cfg: ImitationConfig, data_keys: Sequence[str], rebuild: bool = False):
    """The run's demonstrations (``envs.demos.DemoDataset``): the expert's, collected or read from the cache with
    the run's ``data`` settings, or the imported dataset of ``data.source``. ``data_keys``: the observations they
    must hold (the agent's plus its clock keys); ``cfg`` with its action noise resolved
    (:func:`with_default_action_noise`)."""
    from envs.demos import collect_demos

    if cfg.data.source != "expert":
        return _imported_demos(cfg, data_keys)
    return collect_demos(
        cfg.task, cfg.data.num_demos, seed=cfg.data.demo_seed,
        env_kwargs=env_kwargs(cfg, _env_observations(data_keys, with_pixels=False)),
        min_success_steps=cfg.data.min_success_steps, stop_after_success=cfg.data.stop_after_success,
        max_attempts=cfg.data.max_attempts, action_noise=cfg.data.action_noise, num_workers=cfg.data.num_workers,
        rebuild=rebuild,
    )


def _run_claimed(cfg: ImitationConfig, build_agent: Callable[..., AgentParts], data_keys: Sequence[str]
                 ) -> dict[str, Any]:
    import torch

    from agents.evaluation import Evaluator, results_table, summarize_runs
    from agents.receding_horizon import RecedingHorizonPolicy
    from agents.run_demos import run_demos, write_demo_record
    from agents.training import RunLogger, StepSeededBatches, Trainer, config_to_dict, distributed
    from agents.training.trainer import apply_num_threads, resolve_device, seed_everything
    from encoders.clock import clock_keys

    apply_num_threads(cfg.train)  # before demos, sampler and model: every stage runs with the configured threads
    cfg = with_default_action_noise(cfg)
    data_keys = tuple(dict.fromkeys([*data_keys, *clock_keys(cfg.model)]))
    from envs import make_env

    seed_everything(cfg.train.seed)
    run_dir = Path(cfg.run_dir)
    device = distributed.rank_device(resolve_device(cfg.train.device))
    timings: dict[str, float] = {}

    # 1. demonstrations (cached by task, observations, sizes, episodes and seed)
    t0 = time.perf_counter()
    with distributed.main_first():  # under torchrun rank 0 collects and caches, the others then read the cache
        # a resume trains on the demos the run recorded (agents/run_demos.py), a new run on its config's
        demos = run_demos(run_dir, cfg, data_keys, rebuild=cfg.data.rebuild and distributed.is_main(),
                          use_record=bool(cfg.train.resume))
    if distributed.is_main():
        write_demo_record(run_dir, demos)
    timings["demos_s"] = time.perf_counter() - t0

    # 2. agent, normalisers fitted on the demonstrations
    shapes = {k: tuple(demos.data[k].shape[1:]) for k in data_keys}
    action_dim = int(demos.data["action"].shape[-1])
    parts = build_agent(cfg.model, shapes, action_dim)
    parts.policy.fit_normalizers(demos.data)

    # 3. training windows (resumable: the batch of step i depends only on (seed, i)); under torchrun each rank
    #    builds only its rows of the global batch (all of it in one process)
    from envs.window_sampler import WindowSampler

    policy = parts.policy
    sampler = WindowSampler(
        demos, n_obs_steps=policy.n_obs_steps, horizon=policy.horizon, keys=list(parts.sampler_keys),
        next_obs=list(parts.next_obs_keys) if parts.next_obs_keys else False, batch_size=cfg.train.batch_size,
        seed=cfg.train.seed, device=device, n_action_steps=policy.n_action_steps,
    )
    batch_size = cfg.train.batch_size
    rows = distributed.rank_share(batch_size)

    def sample(generator: torch.Generator):
        windows = torch.randint(sampler.num_windows, (batch_size,), generator=generator)
        return sampler.batch(windows[rows])

    batches = StepSeededBatches(sample, seed=cfg.train.seed, length=max(1, sampler.num_windows // batch_size))

    # 4. closed-loop evaluation through a Collector (same episodes for every agent: EvalConfig seeds them)
    eval_obs = _env_observations(policy.obs_encoder.obs_keys, with_pixels=cfg.eval.save_video)
    env_factory = functools.partial(make_env, cfg.task, **env_kwargs(cfg, eval_obs))
    evaluator = Evaluator(env_factory, cfg.eval, out_dir=run_dir / "eval",
                          policy_factory=RecedingHorizonPolicy.from_policy, device=device,
                          progress=cfg.train.progress_bar)
    evaluate = EvaluationWithPictures(evaluator, run_dir, title=f"{cfg.agent} {cfg.task} seed {cfg.train.seed}",
                                      hook=parts.on_evaluation and functools.partial(
                                          parts.on_evaluation, run_dir, policy, parts.loss, sampler))
    logger = (RunLogger(run_dir, cfg.wandb, config=config_to_dict(cfg)) if distributed.is_main()
              else distributed.NullLogger(run_dir))

    # 5. train
    try:
        trainer = Trainer(policy, parts.loss, batches, cfg.train, run_dir, evaluate=evaluate, logger=logger,
                          agent=cfg.agent, config=cfg, shard_batches=False)
        fit_summary = trainer.fit()
        timings["train_and_eval_s"] = trainer.elapsed_s  # summed over the processes of a resumed run
        if not distributed.is_main():
            return {"rank": distributed.rank(), "fit": fit_summary}
        if parts.after_training is not None:
            parts.after_training(run_dir, trainer.ema_model, parts.loss, sampler)
    finally:
        evaluator.close()
        logger.close()

    summary = summarize_runs([run_dir], out_dir=run_dir, best_k=cfg.eval.best_k)
    summary["timings"] = timings
    summary["fit"] = {k: v for k, v in fit_summary.items() if isinstance(v, (int, float, str))}
    (run_dir / "run_summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    print(results_table(summary))
    print(f"[rl4d] demos {timings['demos_s']:.0f} s, training + evaluation {timings['train_and_eval_s']:.0f} s; "
          f"outputs in {run_dir}")
    return summary


def replace_model(cfg: ImitationConfig, **model_overrides) -> ImitationConfig:
    """A copy of ``cfg`` with fields of ``cfg.model`` replaced (used by ablation presets)."""
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **model_overrides))
