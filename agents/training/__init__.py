"""Training infrastructure shared by every agent: configs + CLI, trainer, EMA, checkpoints, logging, batch sources.

See ``docs/training.md`` for the walk-through and the resumable batch-source protocol.
"""
from agents.training.batches import StepSeededBatches, batch_generator
from agents.training.checkpoint import (
    CheckpointCorruptError,
    CheckpointManager,
    CheckpointMismatchError,
    NoCheckpointError,
    capture_rng_state,
    load_weights,
    read_checkpoint_meta,
    restore_rng_state,
)
from agents.training.config import (
    EvalConfig,
    ExperimentConfig,
    TrainConfig,
    WandbConfig,
    config_fingerprint,
    config_from_dict,
    config_to_dict,
    load_config,
    parse_config,
    save_config,
)
from agents.training.ema import EMA
from agents.training.logger import RunLogger
from agents.training.trainer import (
    NonFiniteLossError,
    Trainer,
    apply_num_threads,
    resolve_device,
    seed_everything,
)

__all__ = [
    "EMA",
    "CheckpointCorruptError",
    "CheckpointManager",
    "CheckpointMismatchError",
    "EvalConfig",
    "ExperimentConfig",
    "NoCheckpointError",
    "NonFiniteLossError",
    "RunLogger",
    "StepSeededBatches",
    "TrainConfig",
    "Trainer",
    "WandbConfig",
    "apply_num_threads",
    "batch_generator",
    "capture_rng_state",
    "config_fingerprint",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "load_weights",
    "parse_config",
    "read_checkpoint_meta",
    "resolve_device",
    "restore_rng_state",
    "save_config",
    "seed_everything",
]
