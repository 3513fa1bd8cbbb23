"""Walk a TorchRL env's wrapper chain: the env itself, then each env it wraps (``TransformedEnv.base_env``).

One loop for everything that looks for the rl4d base env (or one of its attributes) under transforms:
``envs.factory.get_sim``, ``agents.deploy``. Plain Python, no TorchRL import.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

MAX_DEPTH = 16
"""wrapper layers looked through at most (a guard against a cyclic ``base_env``)."""


def env_layers(env: Any) -> Iterator[Any]:
    """Yield ``env``, ``env.base_env``, ``env.base_env.base_env``, ... (outermost first, at most ``MAX_DEPTH``)."""
    inner = env
    for _ in range(MAX_DEPTH):
        if inner is None:
            return
        yield inner
        inner = getattr(inner, "base_env", None)
