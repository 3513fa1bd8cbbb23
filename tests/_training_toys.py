"""Tiny stand-ins for the training tests: a linear-regression model with dropout, a LossModule that samples
noise from the global torch RNG (like a diffusion loss does), a step-seeded batch source, and a CLI entry point
used by the kill -9 / resume subprocess test::

    python tests/_training_toys.py --run_dir DIR --train.steps 40 --train.checkpoint_every 5 [--sleep_s 0.05]
"""
from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.training import ExperimentConfig, StepSeededBatches, TrainConfig, Trainer, WandbConfig
from agents.training.config import parse_config

IN_DIM, OUT_DIM = 4, 2
TRUE_W = torch.arange(IN_DIM * OUT_DIM, dtype=torch.float32).reshape(OUT_DIM, IN_DIM) / 8.0


class ToyModel(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(IN_DIM, 16), nn.Dropout(0.1), nn.ReLU(), nn.Linear(16, OUT_DIM))
        self.register_buffer("calls", torch.zeros((), dtype=torch.int64))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            self.calls += 1
        return self.net(x)


class ToyLoss(LossModule):
    """``loss_x`` = MSE of the model on ``y`` + a little global-RNG noise; ``abs_err`` as a diagnostic.
    ``nan_at`` makes step ``nan_at`` (seen through ``set_step``) return NaN."""

    def __init__(self, model: nn.Module, nan_at: int = -1) -> None:
        super().__init__()
        self.model = model
        self.nan_at = nan_at
        self.current_step = -1

    def set_step(self, step: int) -> None:
        self.current_step = step

    def forward(self, td: TensorDict) -> TensorDict:
        x = td["x"] + 0.01 * torch.randn_like(td["x"])  # global RNG, as diffusion noise is
        pred = self.model(x)
        loss = ((pred - td["y"]) ** 2).mean()
        if self.current_step == self.nan_at:
            loss = loss * float("nan")
        return TensorDict({"loss_x": loss, "abs_err": (pred - td["y"]).abs().mean().detach()}, batch_size=[])


def make_batches(seed: int, batch_size: int = 16, length: int | None = None) -> StepSeededBatches:
    def sample(g: torch.Generator) -> TensorDict:
        x = torch.randn(batch_size, IN_DIM, generator=g)
        return TensorDict({"x": x, "y": x @ TRUE_W.T}, batch_size=[batch_size])

    return StepSeededBatches(sample, seed=seed, length=length)


def small_train_config(**overrides) -> TrainConfig:
    base = dict(steps=30, batch_size=16, lr=1e-2, warmup_steps=2, checkpoint_every=10, log_every=5,
                device="cpu", progress_bar=False)
    base.update(overrides)
    return TrainConfig(**base)


@dataclass
class ToyConfig(ExperimentConfig):
    agent: str = "toy"
    task: str = "toy/regression"
    sleep_s: float = dataclasses.field(default=0.0, metadata={"fingerprint": False})
    nan_at: int = -1

    def __post_init__(self) -> None:
        super().__post_init__()


def toy_preset() -> ToyConfig:
    return ToyConfig(train=small_train_config(steps=40, checkpoint_every=5), wandb=WandbConfig(mode="disabled"))


class SlowLoss(ToyLoss):
    def __init__(self, model: nn.Module, nan_at: int, sleep_s: float) -> None:
        super().__init__(model, nan_at)
        self.sleep_s = sleep_s

    def forward(self, td: TensorDict) -> TensorDict:
        if self.sleep_s:
            time.sleep(self.sleep_s)
        return super().forward(td)


def main(argv=None) -> None:
    torch.set_num_threads(1)
    cfg = parse_config(ToyConfig, {"toy": toy_preset}, argv, default_preset="toy")
    torch.manual_seed(cfg.train.seed)
    model = ToyModel()
    loss = SlowLoss(model, cfg.nan_at, cfg.sleep_s)
    trainer = Trainer(model, loss, make_batches(cfg.train.seed, cfg.train.batch_size), cfg.train, cfg.run_dir,
                      agent=cfg.agent, config=cfg)
    trainer.fit()


if __name__ == "__main__":
    main()
