"""Diffusion agents: policy, normaliser, receding-horizon execution, agent builders (import from submodules)."""
