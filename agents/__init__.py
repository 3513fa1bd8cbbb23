"""Diffusion agents: policy, normaliser, receding-horizon execution, agent builders (import from submodules).

``agents.load_policy(run_dir)`` (from ``agents.deploy``) is exported here, loaded on first use.
"""
from common.lazy_exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {"load_policy": "agents.deploy", "DeployedPolicy": "agents.deploy"})
