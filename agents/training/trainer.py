"""The training loop shared by every agent: AdamW + warm-up/cosine LR, EMA, clipping, AMP, checkpoints, logging.

One step (``step`` = number of optimiser steps already taken, 0-based index of the step being computed)::

    batch = next(batches) -> device
    loss_module.set_step(step)                      (if the loss has it: auxiliary-loss schedules)
    out = loss_module(batch)                        TensorDict: loss_* scalars + diagnostics
    total = sum(out[k] for k starting with "loss_") (non-finite -> NonFiniteLossError, nothing written)
    backward (GradScaler for fp16), clip grad norm, AdamW step, LR scheduler step, EMA update
    every log_every: log means of losses/diagnostics, lr, grad_norm, steps/s
    every eval_every and at the end: evaluate(ema_model) -> dict, logged as eval/*, appended to evals.jsonl
    every checkpoint_every and at the end: atomic checkpoint (keep the last K)

Evaluation runs under a saved-and-restored RNG state, so evaluating (or not) never changes the training
trajectory; together with the checkpointed RNG, optimiser, scheduler, EMA and batch-source state this makes a
killed-and-resumed run bitwise equal to an uninterrupted one on CPU.

Resuming checks the checkpoint before ``config.json`` is rewritten, falls back past damaged checkpoints, drops the
``metrics.jsonl`` / ``evals.jsonl`` records past the checkpoint's step (the resumed run writes them again) and
carries the wall time on (``elapsed_s``). Ctrl-C finishes the current step, saves a checkpoint and prints the
command that resumes (``interrupt.py``). An evaluation that fails (e.g. an env worker killed) saves a checkpoint of
its step marked for evaluation too, so the resume evaluates it first; a failure outside the program
(``RunFailure``) is re-raised as one line saying so, anything else keeps its traceback after that line.

Under ``torchrun`` (``distributed.py``) the loss module runs inside ``DistributedDataParallel``, each rank trains on
its share of the step's global batch, the loss terms are averaged over the ranks before the NaN guard (so every
rank stops at the same step) and only rank 0 writes; every rank evaluates (the evaluator splits the episodes).
Without torchrun none of this runs: the single-process run is unchanged.
"""
from __future__ import annotations

import contextlib
import inspect
import json
import logging
import math
import random
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.training import distributed
from agents.training.checkpoint import (
    CheckpointManager,
    capture_rng_state,
    read_checkpoint_meta,
    restore_rng_state,
)
from agents.training.config import TrainConfig, save_config
from agents.training.ema import EMA
from agents.training.interrupt import StepBoundaryInterrupt, TrainingInterrupted, resume_command
from agents.training.logger import RunLogger, drop_records_after
from agents.training.run_dir import hold_run_dir_lock
from agents.training.user_errors import ConfigError, RunFailure, is_run_failure

__all__ = ["NonFiniteLossError", "Trainer", "apply_num_threads", "make_adamw", "resolve_device", "seed_everything"]

log = logging.getLogger(__name__)


class NonFiniteLossError(FloatingPointError):
    """A loss term or the gradient norm became NaN/inf; the message names the step and the key."""


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA). Call it before building the model for reproducible inits."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def apply_num_threads(cfg: TrainConfig) -> int:
    """Set torch's intra-op CPU threads to ``cfg.num_threads`` (None leaves torch's default); returns the count in
    effect. Idempotent: the runner calls it before collecting demos, the trainer again when it is built."""
    if cfg.num_threads is not None and torch.get_num_threads() != cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    return torch.get_num_threads()


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when available else cpu; ``cuda`` without a GPU is a clear error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device='cuda' but no CUDA device is available; use 'auto' or 'cpu'")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"train.device must be auto|cpu|cuda, got {name!r}")
    return torch.device(name)


def _unique_trainable(*modules: nn.Module) -> list[nn.Parameter]:
    seen, out = set(), []
    for m in modules:
        for p in m.parameters():
            if p.requires_grad and id(p) not in seen:
                seen.add(id(p))
                out.append(p)
    return out


def make_adamw(params: list[nn.Parameter], cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with ``cfg``'s settings, fused (one kernel for all tensors) when every parameter is a floating-point
    CPU or CUDA tensor, else torch's default. On CPU the default is a per-tensor Python loop (``foreach`` is no
    faster there); fused AdamW took the quick DP3 model's optimiser step from ~38 to ~8 ms (7.5M parameters) and
    agrees with the loop to ~1 ulp per step (1.2e-7 after 20 steps on the same gradients)."""
    kw = {"lr": cfg.lr, "betas": cfg.betas, "eps": cfg.eps, "weight_decay": cfg.weight_decay}
    if all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params):
        return torch.optim.AdamW(params, fused=True, **kw)
    return torch.optim.AdamW(params, **kw)


class Trainer:
    """Trains ``model`` by minimising the ``loss_*`` entries of ``loss_module(batch)``.

    Args:
        model: the policy network that is evaluated; its EMA copy is ``trainer.ema_model``.
        loss_module: a ``LossModule`` (usually holding ``model``) returning a TensorDict of ``loss_*`` scalars
            plus optional scalar diagnostics. Its parameters (e.g. auxiliary world models) are trained too.
        batches: a batch source (see ``agents.training.batches`` for the resumable protocol).
        cfg: the ``TrainConfig``.
        run_dir: where checkpoints, ``metrics.jsonl``, ``evals.jsonl`` and ``config.json`` go.
        evaluate: ``evaluate(ema_model) -> dict`` (a ``step=`` keyword is passed when it accepts one).
        logger: a ``RunLogger``; a JSONL-only one is made (and closed) when None.
        agent: agent name stored in checkpoints (resume refuses another agent's checkpoints).
        config: the full experiment config (saved with the run and fingerprinted); defaults to ``cfg``.
        shard_batches: under torchrun, keep this rank's rows (``distributed.rank_share``) of each global batch of
            ``cfg.batch_size``; False when the source yields this rank's share itself (``run_imitation`` does, to
            build only the windows it trains on). Ignored in one process.
    """

    def __init__(self, model: nn.Module, loss_module: nn.Module, batches: Iterable, cfg: TrainConfig,
                 run_dir: str | Path, evaluate: Callable[..., Mapping[str, Any]] | None = None,
                 logger: RunLogger | None = None, *, agent: str = "agent", config: Any = None,
                 shard_batches: bool = True) -> None:
        if not isinstance(cfg, TrainConfig):
            raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.device = distributed.init_distributed(resolve_device(cfg.device), cfg.dist_timeout_s)
        self.rank, self.world_size = distributed.rank(), distributed.world_size()
        self.is_main = self.rank == 0
        self._rows = distributed.rank_share(cfg.batch_size) if self.world_size > 1 else None
        self._shard_batches = shard_batches
        self.amp = cfg.amp if self.device.type == "cuda" else "none"
        if cfg.amp != "none" and self.amp == "none":
            warnings.warn(f"train.amp={cfg.amp!r} ignored: training on CPU", stacklevel=2)
        self.num_threads = apply_num_threads(cfg)
        seed_everything(cfg.seed)

        self.model = model.to(self.device)
        self.loss_module = loss_module.to(self.device)
        self.batches = batches
        self.evaluate = evaluate
        self.config = config if config is not None else cfg
        self._own_logger = logger is None
        if logger is None:
            logger = RunLogger(self.run_dir) if self.is_main else distributed.NullLogger(self.run_dir)
        self.logger = logger

        self.total_steps = self._total_steps()
        self.params = _unique_trainable(self.loss_module, self.model)
        if not self.params:
            raise ValueError("model and loss_module have no trainable parameters")
        self.optimizer = make_adamw(self.params, cfg)
        self.forward_loss = self._distributed_loss() if self.world_size > 1 else self.loss_module
        from diffusers.optimization import get_scheduler

        self.scheduler = get_scheduler("cosine" if cfg.lr_schedule == "cosine" else "constant_with_warmup",
                                       self.optimizer, num_warmup_steps=cfg.warmup_steps,
                                       num_training_steps=self.total_steps)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp == "fp16")
        self.ema = (EMA(self.model, power=cfg.ema_power, max_decay=cfg.ema_max_decay, min_decay=cfg.ema_min_decay,
                        inv_gamma=cfg.ema_inv_gamma) if cfg.ema else None)
        # ModuleDict only groups references (no copies); safetensors stores tensors shared by both once.
        self.modules = nn.ModuleDict({"model": self.model, "loss": self.loss_module})
        self.checkpoints = CheckpointManager(self.run_dir / "checkpoints", agent=agent, config=self.config,
                                             keep=cfg.keep_checkpoints)
        self.agent = agent
        self.step = 0
        self.epoch = 0
        self._iterator = None
        self._window: dict[str, list[torch.Tensor]] = {}
        self._window_start = (0, time.perf_counter())
        self._log_run_facts = True  # the first log record of each fit() carries train/num_threads
        self._elapsed_before = 0.0  # wall time of the earlier processes of a resumed run (from the checkpoint)
        self._fit_started: float | None = None
        self._evaluating = False
        self._eval_pending = False  # the checkpoint was saved by Ctrl-C during this step's evaluation
        self.last_eval: dict[str, Any] = {}
        self.last_metrics: dict[str, float] = {}

    def _distributed_loss(self) -> nn.Module:
        """The loss module inside DDP; ``find_unused_parameters`` on when asked, or (None) when the loss has a step
        schedule (``set_step``: an auxiliary loss may be skipped before its start step)."""
        in_loss = {id(p) for p in self.loss_module.parameters()}
        if any(id(p) not in in_loss for p in self.params):
            raise ValueError("under torchrun every trainable parameter must belong to the loss module (DDP wraps "
                             "it); the model has parameters the loss module does not hold")
        find_unused = self.cfg.ddp_find_unused_parameters
        if find_unused is None:
            find_unused = hasattr(self.loss_module, "set_step")
        return distributed.ddp_loss(self.loss_module, self.device, find_unused)

    # -------------------------------------------------------------------------------------------------------
    @property
    def elapsed_s(self) -> float:
        """Wall time spent in ``fit`` (training + evaluation) over every process of this run, resumes included."""
        running = time.perf_counter() - self._fit_started if self._fit_started is not None else 0.0
        return self._elapsed_before + running

    @property
    def ema_model(self) -> nn.Module:
        """The EMA copy of the model (the model itself when EMA is off). Always in eval mode."""
        return self.ema.model if self.ema is not None else self.model

    def _total_steps(self) -> int:
        if self.cfg.steps is not None:
            return self.cfg.steps
        try:
            per_epoch = len(self.batches)  # type: ignore[arg-type]
        except TypeError as e:
            raise ValueError("train.epochs needs a batch source with len() (batches per epoch); "
                             "use train.steps for infinite sources") from e
        return self.cfg.epochs * per_epoch

    # -------------------------------------------------------------------------------------------------------
    def fit(self) -> dict[str, Any]:
        """Train to ``total_steps`` (resuming first when ``cfg.resume``); returns final metrics + last eval.
        Holds the run dir's lock throughout; a resume is checked before ``config.json`` is written."""
        try:
            with hold_run_dir_lock(self.run_dir) if self.is_main else contextlib.nullcontext():
                return self._fit()
        except Exception as err:
            failure = distributed.collective_failure(err)
            if failure is None:
                raise
            raise RunFailure(f"rank {self.rank} of {self.world_size} at step {self.step}: {failure}") from err
        finally:
            if self._own_logger:
                self.logger.close()

    def _fit(self) -> dict[str, Any]:
        from tqdm.auto import tqdm

        if self.cfg.resume:
            self.checkpoints.verify_newest()  # NoCheckpointError / CheckpointMismatchError before any write
            self.resume()
        if self.is_main:
            save_config(self.config, self.run_dir)
        self._fit_started = time.perf_counter()
        if self._eval_pending:  # interrupted during this step's evaluation last time
            self._evaluate_or_save()
            self._eval_pending = False
        if self.step >= self.total_steps:
            self._say(f"[rl4d] {self.agent}: run already complete at step {self.step}")
            return {"step": self.step, **self.last_metrics, **self.last_eval}
        ranks = f" x {self.world_size} processes (batch {self.cfg.batch_size // self.world_size} each)" \
            if self.world_size > 1 else ""
        self._say(f"[rl4d] training {self.agent}: step {self.step} -> {self.total_steps} on {self.device.type}"
                  f"{ranks}, {self.num_threads} torch thread(s)")
        self._log_run_facts = True
        bar = tqdm(total=self.total_steps, initial=self.step, disable=not (self.cfg.progress_bar and self.is_main),
                   desc=self.agent, dynamic_ncols=True)
        self._window_start = (self.step, time.perf_counter())
        interrupt = StepBoundaryInterrupt()
        try:
            with interrupt:
                while self.step < self.total_steps:
                    with interrupt.step():
                        self.train_step(self._next_batch())
                        bar.update(1)
                        final = self.step == self.total_steps
                        if self.step % self.cfg.log_every == 0 or final:
                            metrics = self._flush_window()
                            bar.set_postfix(loss=f"{metrics.get('loss', float('nan')):.4g}")
                    if final or (self.cfg.eval_every and self.step % self.cfg.eval_every == 0):
                        self._evaluating = True
                        self._evaluate_or_save()
                        self._evaluating = False
                    if final or self.step % self.cfg.checkpoint_every == 0:
                        with interrupt.step():
                            self.save_checkpoint()
        except NonFiniteLossError:
            if self._window:
                self._flush_window()  # log the steps computed before the stop
            raise
        except KeyboardInterrupt:
            raise self._interrupted(torn=interrupt.torn) from None
        finally:
            bar.close()
        return {"step": self.step, **self.last_metrics, **{f"eval/{k}": v for k, v in self.last_eval.items()}}

    def _say(self, line: str) -> None:
        """Print a progress line once (rank 0 only under torchrun)."""
        if self.is_main:
            print(line, flush=True)

    def _evaluate_or_save(self) -> None:
        """:meth:`run_evaluation`; when it fails, first a checkpoint of this step marked ``eval_pending`` (unless
        one is on disk), so that nothing trained is lost and the resume evaluates this step first."""
        try:
            self.run_evaluation()
        except Exception as err:
            latest = self.checkpoints.latest()
            if latest is None or read_checkpoint_meta(latest)["step"] != self.step:
                latest = self.save_checkpoint(eval_pending=True)
            note = (f"checkpoint {latest} (step {self.step}) is saved and its evaluation runs first when resumed: "
                    f"{resume_command()}")
            if is_run_failure(err):
                raise RunFailure(f"{' '.join(str(err).split())}; {note}") from err
            print(f"[rl4d] evaluation at step {self.step} failed ({type(err).__name__}); {note}",
                  file=sys.stderr, flush=True)
            raise

    def _interrupted(self, torn: bool) -> TrainingInterrupted:
        """After Ctrl-C: save a checkpoint of the current step unless it exists or the state may be mid-step;
        print what is on disk and the command that resumes."""
        latest = self.checkpoints.latest()
        saved_step = read_checkpoint_meta(latest)["step"] if latest is not None else None
        if not torn and saved_step != self.step:
            latest, saved_step = self.save_checkpoint(eval_pending=self._evaluating), self.step
        if latest is None:
            msg = f"interrupted at step {self.step} before any checkpoint; nothing to resume from"
        else:
            how = "saved" if saved_step == self.step else "is the last one (interrupted mid-step, nothing saved)"
            msg = (f"interrupted at step {self.step}; checkpoint {latest} (step {saved_step}) {how}. "
                   f"Resume with: {resume_command()}")
        if self.is_main:
            print(f"\n[rl4d] {msg}", file=sys.stderr, flush=True)
        return TrainingInterrupted(msg)

    def _next_batch(self):
        if self._iterator is None:
            self._iterator = iter(self.batches)
        try:
            batch = next(self._iterator)
        except StopIteration:
            self.epoch += 1
            self._iterator = iter(self.batches)
            try:
                batch = next(self._iterator)
            except StopIteration:
                raise ValueError("the batch source yielded no batches") from None
        if self._rows is not None:
            batch = self._rank_rows(batch)
        if hasattr(batch, "to"):
            batch = batch.to(self.device, non_blocking=True)
        return batch

    def _rank_rows(self, batch):
        """Under torchrun: this rank's rows of a global batch (or the source's own share, checked)."""
        per_rank = self.cfg.batch_size // self.world_size
        rows = batch.shape[0] if getattr(batch, "shape", None) else None
        want = self.cfg.batch_size if self._shard_batches else per_rank
        if rows != want:
            what = "global batches of train.batch_size" if self._shard_batches else "this rank's share"
            raise ValueError(f"under torchrun the batch source must yield {what} ({want} rows), got {rows}")
        return batch[self._rows] if self._shard_batches else batch

    def train_step(self, batch) -> dict[str, float]:
        """One optimiser step; returns the loss terms (floats). Raises NonFiniteLossError before any update."""
        self.model.train()
        self.loss_module.train()
        if self.rank > 0:  # rank 0 keeps the run's checkpointed RNG stream; the others re-seed per step
            seed_everything(distributed.rank_step_seed(self.cfg.seed, self.step))
        if hasattr(self.loss_module, "set_step"):
            self.loss_module.set_step(self.step)
        autocast = (torch.autocast("cuda", dtype=torch.bfloat16 if self.amp == "bf16" else torch.float16)
                    if self.amp != "none" else torch.autocast(self.device.type, enabled=False))
        with autocast:
            out = self.forward_loss(batch)
        loss_keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
        if not loss_keys:
            raise KeyError(f"loss module returned no 'loss_*' entries; got keys {list(out.keys())}")
        terms = []
        for k in loss_keys:
            v = out[k]
            if v.numel() != 1:
                raise ValueError(f"{k} has shape {tuple(v.shape)}; every loss_* entry must be a scalar "
                                 "(reduce inside the loss module)")
            terms.append(v.float().reshape(()))
        stacked = torch.stack(terms)
        # one host sync per step: the finiteness check must precede the update; the mean over ranks makes every
        # rank see the same values (and stop at the same step)
        values = distributed.all_mean(stacked.detach()).cpu()
        if not torch.isfinite(values).all():
            bad = {k: float(x) for k, x in zip(loss_keys, values.tolist()) if not math.isfinite(x)}
            raise NonFiniteLossError(
                f"non-finite loss at step {self.step} (0-based; {self.step} steps completed): {bad}. "
                "Nothing was updated or written; the last checkpoint is intact.")
        total = stacked.sum()
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        self.scaler.unscale_(self.optimizer)
        max_norm = self.cfg.grad_clip if self.cfg.grad_clip is not None else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, max_norm)
        if not self.scaler.is_enabled() and not torch.isfinite(grad_norm):
            raise NonFiniteLossError(
                f"non-finite gradient norm ({float(grad_norm)}) at step {self.step} (0-based); losses were "
                f"{dict(zip(loss_keys, values.tolist()))}. Nothing was updated or written.")
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update()
        self.step += 1

        record = dict(zip(loss_keys, values.unbind()))
        record["loss"] = values.sum()
        record["grad_norm"] = grad_norm.detach()
        for k in out.keys():
            if isinstance(k, str) and not k.startswith("loss_"):
                v = out[k]
                if isinstance(v, torch.Tensor) and v.numel() == 1 and (v.is_floating_point() or v.dtype == torch.bool):
                    record[k] = v.detach().float().reshape(())
        for k, v in record.items():
            self._window.setdefault(k, []).append(v)
        return dict(zip(loss_keys, values.tolist()))

    def _flush_window(self) -> dict[str, float]:
        metrics = {k: float(torch.stack([t.float().cpu() for t in v]).mean()) for k, v in self._window.items()}
        start_step, start_time = self._window_start
        now = time.perf_counter()
        metrics["lr"] = self.optimizer.param_groups[0]["lr"]
        metrics["steps_per_s"] = (self.step - start_step) / max(now - start_time, 1e-9)
        metrics["epoch"] = self.epoch
        if self.ema is not None:
            metrics["ema_decay"] = self.ema.decay()
        if self._log_run_facts:
            metrics["num_threads"] = self.num_threads
            self._log_run_facts = False
        self.logger.log({f"train/{k}": v for k, v in metrics.items()}, step=self.step)
        self._window = {}
        self._window_start = (self.step, now)
        self.last_metrics = {f"train/{k}": v for k, v in metrics.items()}
        return metrics

    # -------------------------------------------------------------------------------------------------------
    def run_evaluation(self) -> dict[str, Any]:
        """Call ``evaluate(ema_model)`` under a restored RNG state; log and append to ``evals.jsonl``."""
        if self.evaluate is None:
            return {}
        rng = capture_rng_state()
        was_training = self.model.training
        self.model.eval()
        try:
            kwargs = {}
            try:
                if "step" in inspect.signature(self.evaluate).parameters:
                    kwargs["step"] = self.step
            except (TypeError, ValueError):
                pass
            with torch.no_grad():
                result = dict(self.evaluate(self.ema_model, **kwargs))
        finally:
            restore_rng_state(rng)
            self.model.train(was_training)
        scalars = {k: v for k, v in result.items() if isinstance(v, (int, float, bool))}
        self.last_eval = scalars
        if not self.is_main:  # every rank evaluated its share of the episodes; rank 0 writes the result
            return result
        self.logger.log({f"eval/{k}": v for k, v in scalars.items()}, step=self.step)
        if result.get("video"):
            self.logger.log_video(result["video"], step=self.step)
        with open(self.run_dir / "evals.jsonl", "a") as f:
            f.write(json.dumps({"step": self.step, **scalars}) + "\n")
        return result

    # -------------------------------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        state = {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "rng": capture_rng_state(),
            "epoch": self.epoch,
            "batches": self.batches.state_dict() if hasattr(self.batches, "state_dict") else None,
            "elapsed_s": self.elapsed_s,
        }
        return state

    def save_checkpoint(self, eval_pending: bool = False) -> Path:
        """Checkpoint the current step; ``eval_pending`` marks a step whose evaluation did not finish (Ctrl-C),
        so the resumed run evaluates it first. Under torchrun only rank 0 writes (the ranks hold the same
        weights); the others return the path it writes."""
        if not self.is_main:
            return self.checkpoints.directory / f"step_{self.step:08d}"
        path = self.checkpoints.save(self.step, self.modules, dict(self._state(), eval_pending=eval_pending),
                                     ema_model=self.ema.model if self.ema is not None else None,
                                     extra_meta={"total_steps": self.total_steps})
        log.info("checkpoint %s", path)
        return path

    def resume(self, path: str | Path | None = None) -> bool:
        """Load the given checkpoint, or the newest intact one (damaged ones are skipped and reported); returns
        False when there is none. Records past its step are dropped from the run's JSONL files.

        Only the newest checkpoint keeps the optimiser state (``checkpoint.py``). Resuming from an older one (the
        newer ones were damaged) goes on with fresh AdamW moments rather than refusing: the weights, EMA, LR
        schedule, RNG and batch position are restored, only the moment estimates restart (as after a warm
        restart), and a warning says the run is then no longer bitwise equal to an uninterrupted one."""
        ema_model = self.ema.model if self.ema else None
        if path is None:
            path, state = self.checkpoints.load_newest(self.modules, ema_model=ema_model, optimizer=self.optimizer)
            if path is None:
                self._say(f"[rl4d] no checkpoint in {self.checkpoints.directory}; starting fresh")
                return False
        else:
            path = Path(path)
            state = self.checkpoints.load(path, self.modules, ema_model=ema_model, optimizer=self.optimizer)
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        else:
            print(f"[rl4d] warning: checkpoint {Path(path).name} keeps no optimizer state (only a run's newest "
                  "checkpoint keeps it): resuming with fresh AdamW moments; weights, EMA, "
                  "LR schedule and data order are restored, but the run is no longer bitwise equal to an "
                  "uninterrupted one", file=sys.stderr, flush=True)
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])
        if state.get("batches") is not None:
            if not hasattr(self.batches, "load_state_dict"):
                raise TypeError("checkpoint holds a batch-source state but this batch source has no "
                                "load_state_dict(); use the same kind of source as the original run")
            self.batches.load_state_dict(state["batches"])
        elif not hasattr(self.batches, "state_dict"):
            warnings.warn("the batch source has no state_dict()/load_state_dict(): the resumed run will not see "
                          "the same batches as an uninterrupted one (see agents/training/batches.py)",
                          stacklevel=2)
        self._iterator = None
        self.epoch = int(state["epoch"])
        self.step = int(state["step"])
        restore_rng_state(state["rng"])
        self._elapsed_before = float(state.get("elapsed_s", 0.0))
        self._eval_pending = bool(state.get("eval_pending", False))
        if self.is_main:
            self._drop_replayed_records()
        self._say(f"[rl4d] resumed from {path} at step {self.step}")
        return True

    def _drop_replayed_records(self) -> None:
        """Remove the JSONL records past the resumed step: the resumed run logs those steps again."""
        if hasattr(self.logger, "drop_records_after"):
            self.logger.drop_records_after(self.step)
        drop_records_after(self.run_dir / "evals.jsonl", self.step - 1 if self._eval_pending else self.step)

