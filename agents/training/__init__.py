"""Training infrastructure shared by every agent: configs + CLI, trainer, EMA, checkpoints, logging, batch sources.

See ``docs/training.md`` for the walk-through and the resumable batch-source protocol.

The names below load on first use (PEP 562): a recipe imports its configs and ``parse_config`` (no torch) before
the arguments are parsed, so ``--help`` and a bad flag answer without importing torch.
"""

from __future__ import annotations

from common.lazy_exports import lazy_exports

_EXPORTS = {
    "StepSeededBatches": "agents.training.batches",
    "batch_generator": "agents.training.batches",
    "CheckpointCorruptError": "agents.training.checkpoint",
    "CheckpointManager": "agents.training.checkpoint",
    "CheckpointMismatchError": "agents.training.checkpoint",
    "NoCheckpointError": "agents.training.checkpoint",
    "capture_rng_state": "agents.training.checkpoint",
    "load_weights": "agents.training.checkpoint",
    "read_checkpoint_meta": "agents.training.checkpoint",
    "restore_rng_state": "agents.training.checkpoint",
    "EvalConfig": "agents.training.config",
    "ExperimentConfig": "agents.training.config",
    "TrainConfig": "agents.training.config",
    "WandbConfig": "agents.training.config",
    "config_fingerprint": "agents.training.config",
    "config_from_dict": "agents.training.config",
    "config_to_dict": "agents.training.config",
    "load_config": "agents.training.config",
    "parse_config": "agents.training.config",
    "save_config": "agents.training.config",
    "EMA": "agents.training.ema",
    "RunLogger": "agents.training.logger",
    "NonFiniteLossError": "agents.training.trainer",
    "Trainer": "agents.training.trainer",
    "apply_num_threads": "agents.training.trainer",
    "resolve_device": "agents.training.trainer",
    "seed_everything": "agents.training.trainer",
}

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

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
