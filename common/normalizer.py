"""Min-max normaliser to [-1, 1], fitted on demonstrations and saved with the policy weights.

Each key normalises the leading ``dim`` channels of its last axis (so ``point_cloud`` ``[..., N, 6]`` can be
normalised on xyz only with ``dim=3``, leaving rgb untouched). Statistics are buffers, so they travel in the
``state_dict``. Constant channels (max == min) map to 0 and back to the constant: no division by zero.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

_EPS = 1e-6


def _buffer_name(key) -> str:
    return "__".join(key) if isinstance(key, tuple) else str(key)


class MinMaxNormalizer(nn.Module):
    """``normalize(key, x) = x * scale + offset`` maps [min, max] to [-1, 1]; ``unnormalize`` is its inverse.

    Args:
        dims: ``{key: D}`` — how many leading channels of the last axis each key normalises. Buffers start as the
            identity (scale 1, offset 0) until :meth:`fit` is called, so a fresh policy can load a saved one.
    """

    def __init__(self, dims: Mapping[str, int]):
        super().__init__()
        self.dims = {k: int(d) for k, d in dims.items()}
        for key, d in self.dims.items():
            if d < 1:
                raise ValueError(f"normaliser dim for {key!r} must be >= 1, got {d}")
            name = _buffer_name(key)
            self.register_buffer(f"scale_{name}", torch.ones(d))
            self.register_buffer(f"offset_{name}", torch.zeros(d))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def keys(self) -> list:
        return list(self.dims)

    def _params(self, key) -> tuple[torch.Tensor, torch.Tensor]:
        if key not in self.dims:
            raise KeyError(f"normaliser has no statistics for {key!r}; known keys: {self.keys()}")
        name = _buffer_name(key)
        return getattr(self, f"scale_{name}"), getattr(self, f"offset_{name}")

    @torch.no_grad()
    def fit(self, data: Mapping) -> MinMaxNormalizer:
        """Fit every key from ``data[key]`` ``[..., >=D]`` (all leading axes are samples); returns self."""
        for key, d in self.dims.items():
            if key not in data.keys():  # noqa: SIM118 (keys() view: one membership rule for a dict and a TensorDict)
                raise KeyError(f"cannot fit normaliser: {key!r} missing from the data (has {list(data.keys())})")
            x = torch.as_tensor(data[key])
            if x.shape[-1] < d:
                raise ValueError(f"{key!r} has {x.shape[-1]} channels, the normaliser expects at least {d}")
            x = x[..., :d].reshape(-1, d)
            if x.shape[0] == 0:
                raise ValueError(f"cannot fit normaliser on an empty {key!r}")
            lo, hi = x.amin(0).double(), x.amax(0).double()
            span = hi - lo
            constant = span < _EPS
            scale = torch.where(constant, torch.ones_like(span), 2.0 / span.clamp_min(_EPS))
            offset = torch.where(constant, -lo, -1.0 - lo * scale)
            s, o = self._params(key)
            s.copy_(scale.to(s.dtype))
            o.copy_(offset.to(o.dtype))
        self.fitted.fill_(True)
        return self

    def normalize(self, key, x: torch.Tensor) -> torch.Tensor:
        scale, offset = self._params(key)
        d = scale.shape[0]
        head = x[..., :d].to(scale.dtype) * scale + offset
        return head if x.shape[-1] == d else torch.cat([head, x[..., d:].to(head.dtype)], dim=-1)

    def unnormalize(self, key, x: torch.Tensor) -> torch.Tensor:
        scale, offset = self._params(key)
        d = scale.shape[0]
        head = (x[..., :d] - offset) / scale
        return head if x.shape[-1] == d else torch.cat([head, x[..., d:]], dim=-1)
