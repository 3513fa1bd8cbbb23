"""``DiffusionPolicy``: observation encoder + noise network + diffusers schedulers, with the normalisers inside.

Training noise comes from a ``DDPMScheduler`` (``num_train_timesteps``, default 100); sampling runs a
``DDIMScheduler`` over ``num_inference_steps`` (default 10) with the same betas (``squaredcos_cap_v2``),
``clip_sample=True`` and ``prediction_type`` "epsilon" (predict the noise) or "sample" (predict x0, DP3's choice).
Actions are normalised to [-1, 1] by ``action_normalizer`` (fitted on demonstrations with :meth:`fit_normalizers`)
and de-normalised on the way out; observation normalisation lives in the encoder.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from tensordict import TensorDictBase
from torch import nn

from agents.diffusion_config import check_diffusion_settings
from common.normalizer import MinMaxNormalizer
from encoders.observation import ObservationEncoder


class DiffusionPolicy(nn.Module):
    """Args:
        obs_encoder: :class:`ObservationEncoder` producing the ``[B, To*D]`` condition, or an encoder with the same
            interface whose condition is a TensorDict ``[B]`` (DiffuView's tokens).
        noise_net: ``(sample [B, Tp, A], timestep [B], cond) -> [B, Tp, A]`` for the encoder's condition (e.g.
            ``ConditionalUnet1D`` for ``[B, To*D]``).
        action_dim, horizon (Tp), n_obs_steps (To), n_action_steps (Ta): the timeline (see ``receding_horizon``).
        num_train_timesteps, num_inference_steps, prediction_type, beta_schedule, clip_sample: diffusion settings.
        action_key: the action key in batches and in the normaliser.
    """

    def __init__(
        self,
        obs_encoder: ObservationEncoder,
        noise_net: nn.Module,
        action_dim: int,
        horizon: int,
        n_obs_steps: int,
        n_action_steps: int,
        num_train_timesteps: int = 100,
        num_inference_steps: int = 10,
        prediction_type: str = "epsilon",
        beta_schedule: str = "squaredcos_cap_v2",
        clip_sample: bool = True,
        action_key: str = "action",
    ):
        super().__init__()
        check_diffusion_settings(horizon, n_obs_steps, n_action_steps, num_train_timesteps, num_inference_steps,
                                 prediction_type, beta_schedule)
        if obs_encoder.n_obs_steps != n_obs_steps:
            raise ValueError(f"obs_encoder uses {obs_encoder.n_obs_steps} obs steps, the policy {n_obs_steps}")
        if hasattr(noise_net, "check_horizon"):
            noise_net.check_horizon(horizon)
        self.obs_encoder = obs_encoder
        self.noise_net = noise_net
        self.action_normalizer = MinMaxNormalizer({action_key: action_dim})
        self.action_dim = action_dim
        self.horizon = horizon
        self.n_obs_steps = n_obs_steps
        self.n_action_steps = n_action_steps
        self.num_inference_steps = num_inference_steps
        self.prediction_type = prediction_type
        self.action_key = action_key
        sched = {"num_train_timesteps": num_train_timesteps, "beta_schedule": beta_schedule,
                 "clip_sample": clip_sample, "prediction_type": prediction_type}
        self.train_scheduler = DDPMScheduler(**sched, variance_type="fixed_small")
        self.sample_scheduler = DDIMScheduler(**sched, set_alpha_to_one=True, steps_offset=0)

    # --- normalisation -------------------------------------------------------------------------------------------
    def fit_normalizers(self, data: Mapping) -> DiffusionPolicy:
        """Fit action and observation normalisers from flat demonstration data ``{key: [T, ...]}``.

        ``data`` may be a TensorDict (e.g. ``replay_buffer[:]``) or a dict; it needs ``action`` and every obs key
        the encoder normalises. Rows flagged ``is_terminal_obs`` (the final observation of an episode, stored with
        a zero action) count for the observations but not for the actions.
        """
        actions = data[self.action_key]
        terminal = data["is_terminal_obs"] if "is_terminal_obs" in data.keys() else None  # noqa: SIM118 (TensorDict)
        if terminal is not None:
            actions = actions[~torch.as_tensor(terminal).reshape(actions.shape[0], -1).any(-1)]
        self.action_normalizer.fit({self.action_key: actions})
        self.obs_encoder.normalizer.fit(data)
        return self

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return self.action_normalizer.normalize(self.action_key, action)

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return self.action_normalizer.unnormalize(self.action_key, action)

    # --- encoding and sampling -----------------------------------------------------------------------------------
    def encode(self, obs: TensorDictBase | Mapping) -> torch.Tensor | TensorDictBase:
        """``{key: [B, To, ...]}`` (or a td with ``("obs", key)``) -> condition ``[B, D]`` (or the encoder's
        TensorDict ``[B]``)."""
        if isinstance(obs, TensorDictBase) and "obs" in obs.keys():  # noqa: SIM118 (TensorDict)
            obs = obs.get("obs")
        return self.obs_encoder.encode({k: obs[k] for k in self.obs_encoder.obs_keys})

    def sample(self, condition: torch.Tensor | TensorDictBase, generator: torch.Generator | None = None
               ) -> torch.Tensor:
        """DDIM-sample normalised action chunks ``[B, Tp, A]`` for a fixed condition ``[B, To*D]`` (or a TensorDict
        ``[B]`` with a device and one dtype)."""
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(self.num_inference_steps)
        x = torch.randn(
            (condition.shape[0], self.horizon, self.action_dim), generator=generator,
            device=condition.device if generator is None else generator.device, dtype=condition.dtype,
        ).to(condition.device)
        reuse = getattr(self.noise_net, "reuse_kernels", None)
        with reuse() if reuse is not None and not torch.is_grad_enabled() else contextlib.nullcontext():
            plan = getattr(self.noise_net, "plan_conditioning", None)  # optional: precompute per-step FiLM
            if reuse is not None and plan is not None and not torch.is_grad_enabled():
                plan(scheduler.timesteps, condition)
            for t in scheduler.timesteps:
                model_out = self.noise_net(x, t.to(condition.device), condition)
                x = scheduler.step(model_out, t, x).prev_sample
        return x

    @torch.no_grad()
    def predict_action(self, obs: TensorDictBase | Mapping, generator: torch.Generator | None = None) -> torch.Tensor:
        """Observation window ``{key: [B, To, ...]}`` -> de-normalised action chunk ``[B, Tp, A]``.

        The condition is computed once per chunk and reused at every denoising step. Deterministic given
        ``generator`` (initial noise; DDIM with eta 0 adds none afterwards).
        """
        condition = self.encode(obs)
        return self.unnormalize_action(self.sample(condition, generator))

    def executed_slice(self) -> slice:
        """Which chunk steps are executed: ``[To-1, To-1+Ta)`` (see ``agents.receding_horizon``)."""
        start = self.n_obs_steps - 1
        return slice(start, start + self.n_action_steps)

    def forward(self, obs: TensorDictBase | Mapping) -> torch.Tensor:
        return self.predict_action(obs)
