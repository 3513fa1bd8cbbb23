"""``DiffusionConfig``: the timeline and scheduler settings every diffusion agent's config inherits, checked once.

``DPConfig``, ``DP3Config`` (and so ``DP4Config``) and ``DiffuViewConfig`` subclass it; a subclass only restates
a field to change its default (``horizon: int = 4``), which keeps the field where the base puts it, so the
flags stay flat (``--model.horizon``) and the saved configs and their fingerprints keep their names and values.
:func:`check_diffusion_settings` is also what :class:`agents.diffusion_policy.DiffusionPolicy` checks its
arguments with. Torch-free: a recipe's ``--help`` imports the configs without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

from envs.timeline import check_timeline

__all__ = ["BETA_SCHEDULES", "PREDICTION_TYPES", "DiffusionConfig", "check_diffusion_settings"]

PredictionType = Literal["epsilon", "sample"]
"""what the noise net predicts: the noise, or the clean action chunk (x0, DP3's choice)."""
BetaSchedule = Literal["linear", "scaled_linear", "squaredcos_cap_v2"]
"""the beta schedules diffusers' DDPM (training) and DDIM (sampling) schedulers both implement."""
PREDICTION_TYPES: tuple[str, ...] = get_args(PredictionType)
BETA_SCHEDULES: tuple[str, ...] = get_args(BetaSchedule)


def check_diffusion_settings(horizon: int, n_obs_steps: int, n_action_steps: int, num_train_timesteps: int,
                             num_inference_steps: int, prediction_type: str, beta_schedule: str) -> None:
    """``ValueError`` for a timeline whose executed actions leave the chunk (:func:`envs.timeline.check_timeline`),
    an unknown prediction type or beta schedule, or not ``1 <= num_inference_steps <= num_train_timesteps``."""
    check_timeline(horizon, n_obs_steps, n_action_steps)
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")
    if beta_schedule not in BETA_SCHEDULES:
        raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {beta_schedule!r}")
    if not 1 <= num_inference_steps <= num_train_timesteps:
        raise ValueError(
            f"need 1 <= num_inference_steps ({num_inference_steps}) <= num_train_timesteps ({num_train_timesteps})"
        )


@dataclass
class DiffusionConfig:
    """Timeline (``To``, ``Tp``, ``Ta``; see ``envs.window_sampler``) and DDPM-train / DDIM-sample settings.

    Defaults are Diffusion Policy's (Chi et al. 2023): horizon 16, To 2, Ta 8, 100 training steps, DDIM 10,
    epsilon prediction, squared-cosine betas, clipped samples.
    """

    horizon: int = 16                     # Tp: predicted actions per chunk
    n_obs_steps: int = 2                  # To: observation frames conditioning a chunk
    n_action_steps: int = 8               # Ta: actions executed per chunk
    num_train_timesteps: int = 100
    num_inference_steps: int = 10         # DDIM steps when sampling
    prediction_type: PredictionType = "epsilon"
    beta_schedule: BetaSchedule = "squaredcos_cap_v2"
    clip_sample: bool = True

    def __post_init__(self):
        check_diffusion_settings(self.horizon, self.n_obs_steps, self.n_action_steps, self.num_train_timesteps,
                                 self.num_inference_steps, self.prediction_type, self.beta_schedule)
