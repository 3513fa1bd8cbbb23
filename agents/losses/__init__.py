"""Loss modules: ``diffusion_loss.DiffusionLoss`` and the auxiliary-loss rule in ``composite``."""
