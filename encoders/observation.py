"""``ObservationEncoder``: per-key encoders applied to each observation frame, concatenated into one condition.

Reads ``("obs", key)`` ``[B, To, ...]`` for each configured key, folds time into the batch, encodes each key,
concatenates the per-frame features (key order as given) and flattens time: ``"condition"`` ``[B, To * D]``
(oldest frame first). Keys listed in the optional ``normalizer`` are normalised first.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from common.normalizer import MinMaxNormalizer


class ObservationEncoder(TensorDictModuleBase):
    """Args:
        encoders: ``{obs key: module}``; a module maps ``[M, ...]`` to ``[M, ...feature]`` (flattened per frame).
        shapes: ``{obs key: per-step shape}`` (no batch or time dims), used to infer the feature size.
        n_obs_steps: To.
        normalizer: optional :class:`MinMaxNormalizer` over (a subset of) the obs keys, saved with the weights.
        obs_prefix: the sub-tensordict holding the windowed observations (``"obs"``).
        condition_key: output key of the condition (``"condition"``).
    """

    def __init__(
        self,
        encoders: Mapping[str, nn.Module],
        shapes: Mapping[str, tuple[int, ...]],
        n_obs_steps: int,
        normalizer: MinMaxNormalizer | None = None,
        obs_prefix: str = "obs",
        condition_key: str = "condition",
    ):
        super().__init__()
        if not encoders:
            raise ValueError("ObservationEncoder needs at least one per-key encoder")
        missing = [k for k in encoders if k not in shapes]
        if missing:
            raise KeyError(f"no shape given for observation keys {missing}; shapes has {list(shapes)}")
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.obs_keys = list(encoders)
        self.encoders = nn.ModuleDict({k: m for k, m in encoders.items()})
        self.shapes = {k: tuple(shapes[k]) for k in self.obs_keys}
        self.n_obs_steps = n_obs_steps
        self.normalizer = normalizer if normalizer is not None else MinMaxNormalizer({})
        self.condition_key = condition_key
        self.in_keys = [(obs_prefix, k) for k in self.obs_keys]
        self.out_keys = [condition_key]
        self.feature_dims = self._infer_feature_dims()
        self.frame_dim = sum(self.feature_dims.values())
        self.out_dim = self.frame_dim * n_obs_steps

    @torch.no_grad()
    def _infer_feature_dims(self) -> dict[str, int]:
        dims = {}
        was_training = self.training
        self.eval()
        for k, enc in self.encoders.items():
            p = next(enc.parameters(), None)
            dummy = torch.zeros((1, *self.shapes[k]), device=p.device if p is not None else None)
            dims[k] = int(enc(dummy).reshape(1, -1).shape[1])
        self.train(was_training)
        return dims

    def encode(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``{key: [B, To, ...]}`` (raw) -> condition ``[B, To*D]``."""
        feats = []
        batch = None
        for k in self.obs_keys:
            x = obs[k]
            if x.ndim < 2 or x.shape[1] != self.n_obs_steps or tuple(x.shape[2:]) != self.shapes[k]:
                raise ValueError(
                    f"obs {k!r} must be [B, {self.n_obs_steps}, {', '.join(map(str, self.shapes[k]))}], "
                    f"got {tuple(x.shape)}"
                )
            batch = x.shape[0]
            if k in self.normalizer.dims:
                x = self.normalizer.normalize(k, x)
            f = self.encoders[k](x.reshape(batch * self.n_obs_steps, *x.shape[2:]))
            feats.append(f.reshape(batch, self.n_obs_steps, -1))
        return torch.cat(feats, dim=-1).reshape(batch, -1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = {k: tensordict.get(ik) for k, ik in zip(self.obs_keys, self.in_keys)}
        tensordict.set(self.condition_key, self.encode(obs))
        return tensordict
