"""PEP 562 lazy exports: a package's public names load their submodule on first use, not at ``import package``.

Used by ``envs``, ``world_models`` and ``agents`` so that light submodules (cameras, the renderer) import without
MuJoCo, the simulators or TorchRL, e.g. on a bare GPU machine (``scripts/device_check.sh``).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` whose ``exports`` map public name -> defining submodule."""
    namespace = vars(sys.modules[package])

    def __getattr__(name: str) -> object:
        if name in exports:
            value = getattr(importlib.import_module(exports[name]), name)
            namespace[name] = value  # later lookups skip __getattr__
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
