"""Typed run configs: dataclasses validated in ``__post_init__``, CLI overrides through ``tyro``, presets.

Each agent defines one run config that subclasses :class:`ExperimentConfig` (adding its model fields, e.g.
``agents.dp3.DP3RunConfig``); its recipe names a few presets and calls :func:`parse_config` (through
``agents.recipe_runner``)::

    cfg = parse_config(DP3RunConfig, presets={"quick": quick, "paper": paper}, default_preset="quick")

    $ python recipes/dp3_metaworld.py --preset quick --train.lr 3e-4 --wandb.mode online --eval.episodes 10

Flags are the dotted field paths (``--train.weight_decay`` or ``--train.weight-decay``); booleans take a value
(``--train.ema False``) so the same ``--key value`` form works for every field, which is what the sweep runner
emits. Unknown flags, bad values and impossible combinations stop with a message naming the field.

Fields whose value does not change what a run computes (device, logging, wandb, resume, evaluation settings) carry
``metadata={"fingerprint": False}``; :func:`config_fingerprint` hashes every other field, and checkpoints refuse
to resume under a config with a different fingerprint (see ``checkpoint.py``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from agents.training.user_errors import ConfigError

__all__ = [
    "EvalConfig",
    "ExperimentConfig",
    "TrainConfig",
    "WandbConfig",
    "config_fingerprint",
    "config_from_dict",
    "config_to_dict",
    "fingerprint_items",
    "load_config",
    "parse_config",
    "save_config",
]

C = TypeVar("C")

_RUNTIME = {"fingerprint": False}  # metadata for fields that do not change the computed result


def _runtime(default: Any = dataclasses.MISSING, **kw) -> Any:
    """A dataclass field excluded from the config fingerprint (logging, device, evaluation, resume...)."""
    if default is dataclasses.MISSING:
        return field(metadata=_RUNTIME, **kw)
    return field(default=default, metadata=_RUNTIME, **kw)


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass
class TrainConfig:
    """Optimisation, schedule, EMA, precision, seeding and bookkeeping of one training run.

    Length: give exactly one of ``steps`` (optimiser steps) or ``epochs`` (passes over a batch source that has
    ``len()``; the trainer multiplies). The LR warms up linearly for ``warmup_steps`` then follows ``lr_schedule``
    (``cosine`` decays to 0 at the last step, as DP/DP3 do with diffusers' scheduler; ``constant`` stays flat).

    EMA (kept for evaluation): decay at step k is ``1 - (1 + k / ema_inv_gamma) ** -ema_power`` clipped to
    ``[ema_min_decay, ema_max_decay]`` (0 at k = 0: the first update copies the weights) - Diffusion Policy's / DP3's
    schedule with power 0.75 and max 0.9999, so the average follows the raw weights closely early on and slowly later.
    """

    steps: int | None = 3000
    """total optimiser steps (None when ``epochs`` is given)."""
    epochs: int | None = None
    """passes over the batch source (needs ``len(batches)``); None when ``steps`` is given."""
    batch_size: int = 128
    """samples per batch (read by the recipe's sampler; recorded here so it is saved and swept with the run). The
    global batch: under torchrun each of W processes trains on batch_size / W of it (it must divide), so a run
    computes the same updates on any number of processes and the LR needs no scaling (docs/scaling.md)."""
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    warmup_steps: int = 500
    lr_schedule: Literal["cosine", "constant"] = "cosine"
    grad_clip: float | None = 1.0
    """max global gradient norm; None disables clipping (the norm is still computed and logged)."""
    ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    ema_min_decay: float = 0.0
    ema_inv_gamma: float = 1.0
    amp: Literal["none", "bf16", "fp16"] = _runtime("none")
    """autocast dtype on CUDA (fp16 adds a GradScaler); always off on CPU."""
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = _runtime("auto")
    num_threads: int | None = _runtime(1)
    """torch intra-op CPU threads, set once when the run starts (``agents.training.apply_num_threads``); None
    leaves torch's default (one per core). 1 suits the small ops of these models on a few shared CPU cores
    (CONVENTIONS.md); on a many-core GPU machine pass a larger number or None."""
    checkpoint_every: int = _runtime(1000)
    """steps between checkpoints (a final one is always written)."""
    keep_checkpoints: int = _runtime(3)
    """how many of the newest checkpoints to keep on disk."""
    log_every: int = _runtime(50)
    eval_every: int = _runtime(0)
    """steps between evaluations; 0 = only at the end."""
    resume: bool = _runtime(False)
    """continue from the newest intact checkpoint in the run dir (refused when there is none, or when it was
    written by another agent or config); ``--resume`` for short."""
    overwrite: bool = _runtime(False)
    """start fresh in a run dir that holds a run, after moving that run aside to the hidden sibling
    ``.<run dir name>.old-<timestamp>``; ``--overwrite`` for short. Without it (or --resume) a non-empty run dir
    is refused."""
    progress_bar: bool = _runtime(True)
    dist_timeout_s: float = _runtime(1800.0)
    """under torchrun: seconds a process waits for the others in any collective (gradient all-reduce, evaluation
    gather, the demo-collection barrier) before it fails instead of hanging on a dead or stuck rank."""
    ddp_find_unused_parameters: bool | None = _runtime(None)
    """under torchrun: DDP's ``find_unused_parameters`` (needed when a step leaves trainable parameters out of the
    graph); None = on when the loss has a step schedule (``set_step``, e.g. DP4's delayed world-model loss)."""

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)  # JSON/YAML round trips give lists
        _check((self.steps is None) != (self.epochs is None),
               f"give exactly one of train.steps or train.epochs (got steps={self.steps}, epochs={self.epochs})")
        _check(self.steps is None or self.steps >= 1, f"train.steps must be >= 1, got {self.steps}")
        _check(self.epochs is None or self.epochs >= 1, f"train.epochs must be >= 1, got {self.epochs}")
        _check(self.batch_size >= 1, f"train.batch_size must be >= 1, got {self.batch_size}")
        _check(self.lr > 0, f"train.lr must be > 0, got {self.lr}")
        _check(self.weight_decay >= 0, f"train.weight_decay must be >= 0, got {self.weight_decay}")
        _check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
               f"train.betas must be two numbers in [0, 1), got {self.betas}")
        _check(self.eps > 0, f"train.eps must be > 0, got {self.eps}")
        _check(self.warmup_steps >= 0, f"train.warmup_steps must be >= 0, got {self.warmup_steps}")
        _check(self.steps is None or self.warmup_steps <= self.steps,
               f"train.warmup_steps ({self.warmup_steps}) cannot exceed train.steps ({self.steps})")
        _check(self.grad_clip is None or self.grad_clip > 0,
               f"train.grad_clip must be > 0 or None, got {self.grad_clip}")
        _check(0 <= self.ema_min_decay <= self.ema_max_decay < 1,
               f"need 0 <= train.ema_min_decay <= train.ema_max_decay < 1, got "
               f"{self.ema_min_decay}, {self.ema_max_decay}")
        _check(self.ema_power > 0 and self.ema_inv_gamma > 0, "train.ema_power and train.ema_inv_gamma must be > 0")
        _check(not (self.device == "cpu" and self.amp != "none"),
               f"train.amp={self.amp!r} needs CUDA; with train.device='cpu' use train.amp='none'")
        _check(self.num_threads is None or (isinstance(self.num_threads, int) and self.num_threads >= 1),
               f"train.num_threads must be >= 1 or None (torch's default), got {self.num_threads!r}")
        for name in ("checkpoint_every", "keep_checkpoints", "log_every"):
            _check(getattr(self, name) >= 1, f"train.{name} must be >= 1, got {getattr(self, name)}")
        _check(self.eval_every >= 0, f"train.eval_every must be >= 0 (0 = only at the end), got {self.eval_every}")
        _check(self.dist_timeout_s > 0, f"train.dist_timeout_s must be > 0, got {self.dist_timeout_s}")


@dataclass
class WandbConfig:
    """Weights & Biases logging. ``offline`` (default) writes under ``<run_dir>/wandb`` and never needs network;
    sync later with ``wandb sync``. A local ``metrics.jsonl`` is written in every mode."""

    mode: Literal["offline", "online", "disabled"] = _runtime("offline")
    project: str = _runtime("rl4d")
    entity: str | None = _runtime(None)
    group: str | None = _runtime(None)
    name: str | None = _runtime(None)
    """run name; defaults to the run dir's name."""
    tags: tuple[str, ...] = _runtime(())

    def __post_init__(self) -> None:
        self.tags = tuple(self.tags)
        _check(bool(self.project), "wandb.project must not be empty")


@dataclass
class EvalConfig:
    """Closed-loop evaluation with a TorchRL ``Collector`` over ``n_envs`` env copies.

    Episodes run in waves of ``n_envs``; episode i always runs from seed ``seed + i`` (whatever ``n_envs`` and
    ``parallel``), so every agent evaluated with the same (seed, episodes) sees the same initial states.
    """

    episodes: int = _runtime(20)
    n_envs: int = _runtime(1)
    parallel: bool = _runtime(False)
    """ParallelEnv (spawned workers; the env factory must be picklable) instead of SerialEnv when n_envs > 1."""
    max_steps: int = _runtime(200)
    best_k: int = _runtime(5)
    """the summary reports the mean of the best K evaluations (DP3's protocol) beside the final one."""
    save_video: bool = _runtime(True)
    """one MP4 (GIF without ffmpeg) per evaluation: ``video_episodes`` episodes tiled, each marked green (success)
    or red (failure) with its step counter, from the policy's camera at ``video_size`` (docs/training.md)."""
    video_fps: int = _runtime(20)
    video_size: int = _runtime(256)
    """height in pixels of each episode's tile; frames are re-rendered at this size only for the recorded
    episodes, so the policy still sees its own image size (ManiSkill: its frames upscaled)."""
    video_episodes: int = _runtime(4)
    """how many episodes (the first ones, from seed ``seed`` on) the video shows; at most ``episodes``."""
    backend: Literal["local", "ray"] = _runtime("local")
    """``local``: the env copies run in this process or its ``ParallelEnv`` workers. ``ray``: the episodes are split
    into ``n_envs`` contiguous chunks, each run by one Ray actor with one env (on any machine of a Ray cluster;
    ``pip install 'rl4d[ray]'``, docs/scaling.md); the same episodes and seeds as ``local``."""
    step_timeout_s: float = _runtime(300.0)
    """with ``parallel``: the longest wait for an env worker's reset or step before the evaluation stops with an
    error naming the worker (which is killed); generous, since a simulator's first render can take minutes
    (SAPIEN's took 25-120 s on a loaded machine). Serial envs run in this process and have no such limit."""
    camera_shift_deg: float = _runtime(0.0)
    """evaluate under a camera orbited by this azimuth (degrees); 0 = the training camera."""
    seed: int = _runtime(100_000)
    """base seed of the evaluation episodes (kept far from training seeds)."""
    end_at_success: bool = _runtime(True)
    """an episode ends at its first success, so ``success_rate`` counts the episodes that reach the goal within
    ``max_steps`` (DP3's MetaWorld count), and a solved episode costs only its steps to success. One definition
    for every suite: MetaWorld's own scripted policies often succeed and then undo it (docs/data.md), so success
    at the last step is no measure there. False: every episode runs ``max_steps`` steps and success is scored at
    the last one (DP3's Adroit count; recorded as ``success_rate_last_step`` too)."""

    def __post_init__(self) -> None:
        for name in ("episodes", "n_envs", "max_steps", "best_k", "video_fps", "video_episodes"):
            _check(getattr(self, name) >= 1, f"eval.{name} must be >= 1, got {getattr(self, name)}")
        _check(self.step_timeout_s > 0, f"eval.step_timeout_s must be > 0, got {self.step_timeout_s}")
        _check(self.backend in ("local", "ray"), f"eval.backend must be 'local' or 'ray', got {self.backend!r}")
        _check(not (self.backend == "ray" and self.parallel),
               "eval.parallel is for the local backend; with eval.backend 'ray' each of the eval.n_envs Ray "
               "workers runs one env: drop eval.parallel")
        _check(self.video_size >= 16, f"eval.video_size must be >= 16 pixels, got {self.video_size}")
        _check(self.n_envs <= self.episodes,
               f"eval.n_envs ({self.n_envs}) cannot exceed eval.episodes ({self.episodes})")
        _check(self.episodes % self.n_envs == 0,
               f"eval.episodes ({self.episodes}) must be a multiple of eval.n_envs ({self.n_envs}) "
               "so every wave fills all env copies")


@dataclass
class ExperimentConfig:
    """Base of every recipe's config: who is trained on what, where it is written, and the common sub-configs.
    Recipes subclass it and add their own fields (model sizes, data paths...)."""

    agent: str = "agent"
    """agent name (dp, dp3, dp4, diffuview...); checkpoints of another agent are refused."""
    task: str = "metaworld/reach-v3"
    run_dir: str = _runtime("runs/default")
    train: TrainConfig = field(default_factory=TrainConfig)
    wandb: WandbConfig = field(default_factory=WandbConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        _check(bool(self.agent), "agent must not be empty")
        _check(bool(self.run_dir), "run_dir must not be empty")
        steps = self.train.steps
        if steps is not None and self.train.eval_every:
            _check(self.train.eval_every <= steps,
                   f"train.eval_every ({self.train.eval_every}) exceeds train.steps ({steps}): no evaluation "
                   "would happen before the final one; use train.eval_every=0 for final-only")


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------

def _pop_preset(argv: list[str]) -> tuple[str | None, list[str]]:
    """Remove ``--preset NAME`` / ``--preset=NAME`` from argv (it must be chosen before tyro fills defaults)."""
    rest, name, i = [], None, 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--preset":
            if i + 1 >= len(argv) or argv[i + 1].startswith("--"):
                raise SystemExit("error: --preset needs a name")
            name, i = argv[i + 1], i + 2
            continue
        if arg.startswith("--preset="):
            name = arg.split("=", 1)[1]
        else:
            rest.append(arg)
        i += 1
    return name, rest


def parse_config(
    config_cls: type[C],
    presets: Mapping[str, Callable[[], C]] | None = None,
    argv: Sequence[str] | None = None,
    *,
    default_preset: str | None = None,
    description: str | None = None,
) -> C:
    """Build a config from a preset and command-line overrides.

    Args:
        config_cls: the dataclass (usually an :class:`ExperimentConfig` subclass).
        presets: name -> zero-argument function returning a ``config_cls`` instance.
        argv: arguments without the program name; ``sys.argv[1:]`` when None.
        default_preset: preset used when ``--preset`` is not given; the class defaults when None.

    ``--resume`` and ``--overwrite`` (bare) are shorthand for ``--train.resume True`` / ``--train.overwrite True``.

    Returns the validated config. Unknown flags, bad values and failed validation print tyro's message and exit
    with status 2 (``SystemExit``); an unknown preset raises :class:`ConfigError` (a ``ValueError``) listing the
    valid names.
    """
    import tyro

    presets = dict(presets or {})
    argv = list(sys.argv[1:] if argv is None else argv)
    name, rest = _pop_preset(argv)
    for short in ("resume", "overwrite"):  # --resume = --train.resume True
        if f"--{short}" in rest:
            rest = [a for a in rest if a != f"--{short}"] + [f"--train.{short}", "True"]
    name = name or default_preset
    if name is None:
        default = None
    else:
        if name not in presets:
            raise ConfigError(f"unknown preset {name!r}; valid presets: {sorted(presets) or 'none defined'}")
        default = presets[name]()
        if not isinstance(default, config_cls):
            raise TypeError(f"preset {name!r} returned {type(default).__name__}, expected {config_cls.__name__}")
    if description is None:
        preset_line = (f"--preset NAME picks the defaults ({', '.join(presets)}) before other flags take effect; "
                       if presets else "")
        description = (f"{preset_line}--resume continues the run in --run_dir from its newest intact checkpoint; "
                       "--overwrite moves an existing run in --run_dir aside and starts fresh")
    return tyro.cli(
        config_cls,
        default=default,
        args=rest,
        description=description,
        use_underscores=True,
        config=(tyro.conf.FlagConversionOff,),
    )


# ---------------------------------------------------------------------------------------------------------------
# Serialisation and fingerprint
# ---------------------------------------------------------------------------------------------------------------

def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON-able dict of a (nested) dataclass config; tuples become lists."""
    if not dataclasses.is_dataclass(cfg):
        raise TypeError(f"expected a dataclass config, got {type(cfg).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def config_from_dict(config_cls: type[C], data: Mapping[str, Any]) -> C:
    """Rebuild (and re-validate) a config from :func:`config_to_dict` output; unknown keys are a ``KeyError``."""
    names = {f.name: f for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise KeyError(f"{config_cls.__name__} has no field(s) {unknown}; valid: {sorted(names)}")
    kwargs = {}
    for key, value in data.items():
        ftype = _resolved_field_type(config_cls, key)
        if dataclasses.is_dataclass(ftype) and isinstance(value, Mapping):
            value = config_from_dict(ftype, value)
        kwargs[key] = value
    return config_cls(**kwargs)


def _resolved_field_type(config_cls: type, name: str) -> Any:
    import typing

    hints = typing.get_type_hints(config_cls)
    return hints[name]


def save_config(cfg: Any, run_dir: str | Path) -> Path:
    """Write the resolved config as ``config.json`` and ``config.yaml`` into ``run_dir``; returns the JSON path."""
    import yaml

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    data = config_to_dict(cfg)
    data_with_meta = {"_config_class": f"{type(cfg).__module__}.{type(cfg).__qualname__}",
                      "_fingerprint": config_fingerprint(cfg), **data}
    path = run_dir / "config.json"
    path.write_text(json.dumps(data_with_meta, indent=2) + "\n")
    (run_dir / "config.yaml").write_text(yaml.safe_dump(data_with_meta, sort_keys=False))
    return path


def load_config(config_cls: type[C], path: str | Path) -> C:
    """Read a config written by :func:`save_config` (``.json`` or ``.yaml``, or a run dir)."""
    path = Path(path)
    if path.is_dir():
        path = path / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"no config at {path}")
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(path.read_text())
    else:
        data = json.loads(path.read_text())
    data = {k: v for k, v in data.items() if not k.startswith("_")}
    return config_from_dict(config_cls, data)


def _fingerprinted_leaves(cfg: Any, prefix: str = "") -> Iterator[tuple[str, dataclasses.Field, Any]]:
    """``(dotted key, field, value)`` of every fingerprinted non-dataclass field, nested configs walked through."""
    for f in dataclasses.fields(cfg):
        if not f.metadata.get("fingerprint", True):
            continue
        key, value = f"{prefix}{f.name}", getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            yield from _fingerprinted_leaves(value, prefix=f"{key}.")
        else:
            yield key, f, value


def _as_json(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def fingerprint_items(cfg: Any) -> dict[str, Any]:
    """Flat ``{"train.lr": 1e-4, ...}`` of the fields that define what a run computes (runtime fields dropped)."""
    return {key: _as_json(value) for key, _, value in _fingerprinted_leaves(cfg)}


def fingerprint_defaults(cfg: Any) -> dict[str, Any]:
    """``{"model.global_condition": True, ...}``: each fingerprinted field's *class default* (fields without one are
    left out). Lets a checkpoint written before a field existed resume when the field is at its default."""
    out: dict[str, Any] = {}
    for key, f, _ in _fingerprinted_leaves(cfg):
        if f.default is not dataclasses.MISSING:
            out[key] = _as_json(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            out[key] = _as_json(f.default_factory())
    return out


def config_fingerprint(cfg: Any) -> str:
    """Short stable hash of :func:`fingerprint_items` (16 hex chars)."""
    blob = json.dumps(fingerprint_items(cfg), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
