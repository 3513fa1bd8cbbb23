"""How auxiliary losses join the main loss: ``AuxiliaryLoss`` (weight + schedule) and ``CompositeLoss``.

``CompositeLoss(main, [AuxiliaryLoss(world_model_loss, weight=0.1, start_step=1000, ramp_steps=500)])``:
each call runs ``main`` first (it writes the encoder outputs into the batch), then every auxiliary whose
scheduled weight is non-zero on the *same* batch td, multiplying each of its ``loss_*`` entries by that weight.
Auxiliaries before ``start_step`` are skipped entirely (no compute). The trainer calls ``set_step(i)`` each step.
The schedule: weight 0 before ``start_step``, then a linear ramp over ``ramp_steps`` to ``weight``; with
``decay_start`` a linear decay from there over ``decay_steps`` back to 0 (an auxiliary that shapes the encoders
early and then leaves the policy's loss alone; once at 0 it costs nothing).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule


class AuxiliaryLoss(nn.Module):
    """A loss module with a scheduled weight. ``loss_module(td)`` must return a td of ``loss_*`` entries."""

    def __init__(self, loss_module: nn.Module, weight: float, start_step: int = 0, ramp_steps: int = 0,
                 decay_start: int | None = None, decay_steps: int = 0):
        super().__init__()
        if weight < 0 or start_step < 0 or ramp_steps < 0 or decay_steps < 0:
            raise ValueError(f"weight, start_step, ramp_steps and decay_steps must be >= 0; got {weight}, "
                             f"{start_step}, {ramp_steps}, {decay_steps}")
        if decay_start is not None and decay_start < start_step + ramp_steps:
            raise ValueError(f"decay_start ({decay_start}) must come after the ramp ends "
                             f"(start_step + ramp_steps = {start_step + ramp_steps})")
        self.loss_module = loss_module
        self.weight = float(weight)
        self.start_step = int(start_step)
        self.ramp_steps = int(ramp_steps)
        self.decay_start = None if decay_start is None else int(decay_start)
        self.decay_steps = int(decay_steps)

    def weight_at(self, step: int) -> float:
        if step < self.start_step:
            return 0.0
        if self.decay_start is not None and step >= self.decay_start:
            if step >= self.decay_start + self.decay_steps:
                return 0.0
            return self.weight * (1.0 - (step - self.decay_start + 1) / (self.decay_steps + 1))
        if self.ramp_steps == 0:
            return self.weight
        return self.weight * min(1.0, (step - self.start_step + 1) / self.ramp_steps)


def _union(key_lists) -> list:
    out = []
    for keys in key_lists:
        out.extend(k for k in keys if k not in out)
    return out


class CompositeLoss(LossModule):
    """Main loss + scheduled auxiliaries, one TensorDict with every ``loss_*`` key (summed by the trainer).

    Also reports ``weight_<loss key without 'loss_'>`` diagnostics for each auxiliary entry that ran. Loss keys
    must not collide between modules (a clear error says which did).
    """

    def __init__(self, main: nn.Module, auxiliaries: Sequence[AuxiliaryLoss] = ()):
        super().__init__()
        bad = [a for a in auxiliaries if not isinstance(a, AuxiliaryLoss)]
        if bad:
            raise TypeError(f"auxiliaries must be AuxiliaryLoss instances (wrap them), got {[type(b) for b in bad]}")
        self.main = main
        self.auxiliaries = nn.ModuleList(auxiliaries)
        self.step = 0

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        """Every key the main loss and the auxiliaries read (first occurrence order)."""
        return _union(m.in_keys for m in self._modules_with("in_keys"))

    @property
    def out_keys(self) -> list:
        """Every key the main loss and the auxiliaries write (the ``weight_*`` diagnostics not included)."""
        return _union(m.out_keys for m in self._modules_with("out_keys"))

    def _modules_with(self, attr: str) -> list:
        return [m for m in (self.main, *(a.loss_module for a in self.auxiliaries)) if hasattr(m, attr)]

    def set_step(self, step: int) -> None:
        """Tell the schedule which optimisation step comes next (called by the trainer); auxiliary losses with a
        schedule of their own (``set_step``, e.g. the DP4 world model's dynamics warm-up) get the same step."""
        self.step = int(step)
        for aux in self.auxiliaries:
            if hasattr(aux.loss_module, "set_step"):
                aux.loss_module.set_step(self.step)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = self.main(tensordict).clone(False)
        for aux in self.auxiliaries:
            w = aux.weight_at(self.step)
            if w == 0.0:
                continue
            aux_out = aux.loss_module(tensordict)
            for key, value in aux_out.items():
                if key in out.keys():  # noqa: SIM118 (TensorDict)
                    raise KeyError(f"loss key {key!r} of {type(aux.loss_module).__name__} is already taken")
                if isinstance(key, str) and key.startswith("loss_"):
                    out.set(key, value * w)
                    out.set("weight_" + key[len("loss_"):], value.new_tensor(w))
                else:
                    out.set(key, value)
        return out
