"""Loss modules: ``diffusion_loss.DiffusionLoss``, the auxiliary-loss rule in ``composite``, DP4's ``dp4_loss`` and
the mixture-of-experts balance term in ``moe_balance`` (import from the submodules)."""
