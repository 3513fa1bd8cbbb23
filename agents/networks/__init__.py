"""Noise networks (import from submodules, e.g. ``agents.networks.conditional_unet1d``)."""
