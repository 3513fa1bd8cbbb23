"""``ObservationEncoder``: per-key encoders applied to each observation frame, concatenated into one condition.

Reads ``("obs", key)`` ``[B, To, ...]`` for each configured key, folds time into the batch, encodes each key,
concatenates the per-frame features (key order as given) and flattens time: ``"condition"`` ``[B, To * D]``
(oldest frame first). Keys listed in the optional ``normalizer`` are normalised first.
If ``point_features_key`` is set, the per-point features of the point-cloud encoder (one with
``forward_points``) are written too: ``[B, To, N, C]`` (DP4's Gaussian regressor reads them).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from agents.normalizer import MinMaxNormalizer


class ObservationEncoder(TensorDictModuleBase):
    """Args:
        encoders: ``{obs key: module}``; a module maps ``[M, ...]`` to ``[M, ...feature]`` (flattened per frame).
        shapes: ``{obs key: per-step shape}`` (no batch or time dims), used to infer the feature size.
        n_obs_steps: To.
        normalizer: optional :class:`MinMaxNormalizer` over (a subset of) the obs keys, saved with the weights.
        obs_prefix: the sub-tensordict holding the windowed observations (``"obs"``).
        condition_key: output key of the condition (``"condition"``).
        point_features_key: output key of per-point features, or None to skip them.
        point_features_from: which obs key's encoder provides them (``"point_cloud"``).
    """

    def __init__(
        self,
        encoders: Mapping[str, nn.Module],
        shapes: Mapping[str, tuple[int, ...]],
        n_obs_steps: int,
        normalizer: MinMaxNormalizer | None = None,
        obs_prefix: str = "obs",
        condition_key: str = "condition",
        point_features_key: str | None = None,
        point_features_from: str = "point_cloud",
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
        self.point_features_key = point_features_key
        self.point_features_from = point_features_from
        if point_features_key is not None:
            enc = self.encoders[point_features_from] if point_features_from in self.encoders else None
            if enc is None or not hasattr(enc, "forward_points"):
                raise ValueError(
                    f"point_features_key needs an encoder with forward_points under {point_features_from!r}"
                )
        self.in_keys = [(obs_prefix, k) for k in self.obs_keys]
        self.out_keys = [condition_key] + ([point_features_key] if point_features_key else [])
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

    def encode(self, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``{key: [B, To, ...]}`` (raw) -> (condition ``[B, To*D]``, per-point features ``[B, To, N, C]`` or None)."""
        feats, point_feats = [], None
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
            flat = x.reshape(batch * self.n_obs_steps, *x.shape[2:])
            enc = self.encoders[k]
            if self.point_features_key is not None and k == self.point_features_from:
                per_point, f = enc.forward_points(flat)
                point_feats = per_point.reshape(batch, self.n_obs_steps, *per_point.shape[1:])
            else:
                f = enc(flat)
            feats.append(f.reshape(batch, self.n_obs_steps, -1))
        condition = torch.cat(feats, dim=-1).reshape(batch, -1)
        return condition, point_feats

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = {k: tensordict.get(ik) for k, ik in zip(self.obs_keys, self.in_keys)}
        condition, point_feats = self.encode(obs)
        tensordict.set(self.condition_key, condition)
        if self.point_features_key is not None:
            tensordict.set(self.point_features_key, point_feats)
        return tensordict
