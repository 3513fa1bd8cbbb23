"""torchrun entry points for tests/test_distributed.py.

Training: a deterministic toy regression (no dropout, no loss noise, so one process and W ranks can be compared
number for number) through the real ``Trainer``::

    torchrun --standalone --nproc_per_node 2 tests/_distributed_toys.py --run_dir DIR --train.steps 12 \\
        [--dump_dir D] [--exit_at 8] [--die_rank 1 --die_at 3 [--hang True]] [--width 16]

``--dump_dir`` makes every rank save its final raw and EMA weights to ``D/rank<r>.pt`` (outside the run dir, whose
files only rank 0 may write); ``--exit_at S`` ends every rank at step S (a killed run); ``--die_rank`` /
``--die_at`` ends (or, with ``--hang``, freezes) one rank at one step.

Evaluation: ``python tests/_distributed_toys.py eval OUT.json`` (under torchrun or not) evaluates a fixed linear
policy on MetaWorld reach (4 episodes, 2 env copies) with the real ``Evaluator``; rank 0 writes the result.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _training_toys import IN_DIM, OUT_DIM, make_batches  # noqa: E402

from agents.training import ExperimentConfig, TrainConfig, Trainer, WandbConfig  # noqa: E402
from agents.training.config import parse_config  # noqa: E402

_RUNTIME = {"fingerprint": False}


def exact_model(width: int = 16) -> nn.Module:
    return nn.Sequential(nn.Linear(IN_DIM, width), nn.Tanh(), nn.Linear(width, OUT_DIM))


class ExactLoss(LossModule):
    """``loss_x`` = MSE (a plain mean over the batch, so the mean of W equal shards' losses is the global one)."""

    def __init__(self, model: nn.Module, on_step=None) -> None:
        super().__init__()
        self.model = model
        self.on_step = on_step

    def set_step(self, step: int) -> None:
        if self.on_step is not None:
            self.on_step(step)

    def forward(self, td: TensorDict) -> TensorDict:
        err = self.model(td["x"]) - td["y"]
        return TensorDict({"loss_x": err.pow(2).mean(), "abs_err": err.abs().mean().detach()}, batch_size=[])


def exact_train_config(**overrides) -> TrainConfig:
    base = dict(steps=12, batch_size=16, lr=1e-2, warmup_steps=2, checkpoint_every=6, log_every=3, eval_every=6,
                device="cpu", progress_bar=False)
    base.update(overrides)
    return TrainConfig(**base)


def heldout_mse(model: nn.Module) -> dict:
    """The toy's evaluation: MSE on a fixed held-out batch (same on every rank)."""
    batch = next(iter(make_batches(seed=999, batch_size=64)))
    return {"mse": float((model(batch["x"]) - batch["y"]).pow(2).mean())}


@dataclass
class ExactToyConfig(ExperimentConfig):
    agent: str = "toy"
    task: str = "toy/exact"
    width: int = 16
    dump_dir: str = dataclasses.field(default="", metadata=_RUNTIME)
    exit_at: int = dataclasses.field(default=-1, metadata=_RUNTIME)
    die_rank: int = dataclasses.field(default=-1, metadata=_RUNTIME)
    die_at: int = dataclasses.field(default=-1, metadata=_RUNTIME)
    hang: bool = dataclasses.field(default=False, metadata=_RUNTIME)


def preset() -> ExactToyConfig:
    return ExactToyConfig(train=exact_train_config(), wandb=WandbConfig(mode="disabled"))


def build(cfg: ExactToyConfig, on_step=None) -> tuple[nn.Module, LossModule]:
    torch.manual_seed(cfg.train.seed)
    model = exact_model(cfg.width)
    return model, ExactLoss(model, on_step)


def faults(cfg: ExactToyConfig):
    """The ``set_step`` hook that plays the configured kill / death / hang."""
    from agents.training import distributed

    def on_step(step: int) -> None:
        if step == cfg.exit_at:
            os._exit(3)
        if step == cfg.die_at and distributed.rank() == cfg.die_rank:
            if cfg.hang:
                time.sleep(3600)
            os._exit(7)

    return on_step


def train(argv=None) -> None:
    torch.set_num_threads(1)
    cfg = parse_config(ExactToyConfig, {"exact": preset}, argv, default_preset="exact")
    model, loss = build(cfg, faults(cfg))
    trainer = Trainer(model, loss, make_batches(cfg.train.seed, cfg.train.batch_size), cfg.train, cfg.run_dir,
                      evaluate=heldout_mse, agent=cfg.agent, config=cfg)
    trainer.fit()
    if cfg.dump_dir:
        Path(cfg.dump_dir).mkdir(parents=True, exist_ok=True)
        torch.save({"model": model.state_dict(), "ema": trainer.ema_model.state_dict()},
                   Path(cfg.dump_dir) / f"rank{trainer.rank}.pt")


# ---------------------------------------------------------------------------------------------------------------

def reach_factory():
    from envs import make_env

    return functools.partial(make_env, "metaworld/reach-v3", observations=("agent_pos",), image_size=(32, 32))


def reach_policy():
    from tensordict.nn import TensorDictModule

    lin = nn.Linear(4, 4)
    with torch.no_grad():
        lin.weight.copy_(torch.linspace(-1, 1, 16).reshape(4, 4))
        lin.bias.zero_()
    return TensorDictModule(lin, in_keys=["agent_pos"], out_keys=["action"])


def evaluate(out: str, episodes: int = 4, n_envs: int = 2, max_steps: int = 15) -> None:
    from agents.evaluation import Evaluator
    from agents.training import EvalConfig, distributed

    torch.set_num_threads(1)
    distributed.init_distributed(torch.device("cpu"))
    cfg = EvalConfig(episodes=episodes, n_envs=n_envs, max_steps=max_steps, save_video=False, seed=500)
    with Evaluator(reach_factory(), cfg) as ev:
        result = ev(reach_policy(), step=0)
    if distributed.is_main():
        Path(out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    if sys.argv[1:2] == ["eval"]:
        evaluate(*sys.argv[2:3], *map(int, sys.argv[3:]))
    else:
        run_cli(train)
