"""DiffuView agent (stage 2): pretrained multi-view UNet encoder -> FiLM Q-Former -> noise-routed MoE diffusion head.

Wiring (one policy step, ``To`` frames of ONE deployed camera)::

    ("obs", pixels|depth|intrinsics|extrinsics) [B, To, ...]
        --DiffuViewUNetEncoder (one UNet pass per frame, no denoising loop; frozen when pretrained)-->
        multi-scale up-block features (optionally pooled to <= feature_pool per side)
        --FiLMQFormer (FiLM from the instruction embedding)--> [B, To, K, D]
    ("obs", agent_pos) [B, To, S] --min-max--> MLP --> one more token per frame               [B, To, 1, D]
    condition = TensorDict [B]: tokens [B, To, K+1, D], instruction [B, text_dim]
        --DiffusionPolicy(noise_net=MoETransformerNoiseNet via TokenConditionMoENet)--> action chunk [B, Tp, A]

The encoder is :class:`encoders.diffuview.observation.DiffuViewObservationEncoder`. The instruction embedding
(MiniLM by default; the paper uses CLIP's EoT token, not available offline) is computed ONCE when the agent is
built, from ``env.instruction`` / the task's instruction, and stored as a buffer of the encoder: it travels with
the checkpoint, so evaluating or restoring a policy needs no text model.

Loss: ``CompositeLoss(DiffusionLoss(policy), [AuxiliaryLoss(MoEBalanceLoss(net), moe_balance_weight)])`` -> the
trainer sums ``loss_diffusion`` and ``loss_moe_balance`` (``agents.losses.moe_balance``: Switch-style balance,
1 = balanced, read from the noise network's ``last_aux`` of the forward pass the diffusion loss just ran).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from agents.agent_parts import AgentParts
from agents.diffusion_config import DiffusionConfig
from agents.diffusion_policy import DiffusionPolicy
from agents.dp3 import policy_and_loss_parts
from agents.imitation import ImitationConfig
from agents.losses.composite import AuxiliaryLoss, CompositeLoss
from agents.losses.diffusion_loss import DiffusionLoss
from agents.losses.moe_balance import MoEBalanceLoss
from agents.networks.moe_transformer import MoETransformerConfig, MoETransformerNoiseNet, TokenConditionMoENet
from agents.registry import AgentSpec
from agents.training.user_errors import MissingInputError
from encoders.diffuview.model_config import MultiViewModelConfig
from encoders.diffuview.observation import CAMERA_KEYS, DiffuViewObservationEncoder
from encoders.diffuview.qformer import FiLMQFormer
from encoders.diffuview.unet_encoder import DiffuViewUNetEncoder

__all__ = [
    "PRETRAIN_AGENT",
    "DiffuViewConfig",
    "instruction_embedding",
    "load_pretrained_backbone",
    "make_diffuview_agent",
    "pretrained_backbone_config",
]

log = logging.getLogger(__name__)

PRETRAIN_AGENT = "diffuview_pretrain"
"""agent name of stage-1 runs (``recipes/diffuview_pretrain.py``); checked when loading their weights."""
TEXT_ENCODERS = ("minilm", "hash")


@dataclass
class DiffuViewConfig(DiffusionConfig):
    """DiffuView policy settings: :class:`DiffusionConfig` (chunk of 10) plus the encoder and the MoE head.
    ``paper()``: 8 blocks, width 768, To 2, chunk 10, DDIM 10; ``quick()``: CPU.

    Ablation flags: ``use_plucker`` (must match how the backbone was pretrained), ``use_film`` (Q-Former FiLM),
    ``moe_top_k`` (1 or 2 of ``num_experts``), ``pretrained`` (a stage-1 run dir; None = backbone from scratch,
    the "without pretraining" ablation), ``freeze_encoder`` (False fine-tunes the UNet; None = frozen iff pretrained).
    """

    horizon: int = 10                     # Tp: chunk of predicted actions
    backbone: MultiViewModelConfig = field(default_factory=MultiViewModelConfig)
    pretrained: str | None = None
    """stage-1 run dir (or checkpoint dir) whose EMA weights initialise the UNet; None = random init."""
    freeze_encoder: bool | None = None
    """None = frozen when ``pretrained`` is given, trained with the policy when the backbone starts from scratch."""
    encoder_timestep: int = 10
    use_target_slot: bool = False
    feature_pool: int | None = None
    """average-pool UNet feature maps larger than this (per side) before the Q-Former (fewer memory tokens:
    at 32x32, 16 turns 64 + 256 + 1024 tokens into 64 + 256 + 256, ~3x faster Q-Former training); None = keep."""
    use_plucker: bool = True
    use_film: bool = True
    text_encoder: str = "minilm"
    """``minilm`` (offline MiniLM, 384-d) or ``hash`` (no semantics; tests and smoke runs only)."""
    text_dim: int = 384
    use_state: bool = True
    """add one ``agent_pos`` token per frame."""
    state_key: str = "agent_pos"
    num_queries: int = 16
    qformer_dim: int = 128
    qformer_layers: int = 2
    qformer_heads: int = 4
    width: int = 768
    depth: int = 8
    num_heads: int = 12
    num_experts: int = 4
    moe_top_k: int = 2
    causal: bool = True
    moe_balance_weight: float = 0.01

    def __post_init__(self):
        super().__post_init__()
        if isinstance(self.backbone, Mapping):
            self.backbone = MultiViewModelConfig(**self.backbone)
        if self.backbone.use_plucker != self.use_plucker:
            self.backbone = replace(self.backbone, use_plucker=self.use_plucker)
        if self.moe_top_k not in (1, 2) or self.moe_top_k > self.num_experts:
            raise ValueError(f"moe_top_k must be 1 or 2 (<= num_experts={self.num_experts}), got {self.moe_top_k}")
        if self.text_encoder not in TEXT_ENCODERS:
            raise ValueError(f"text_encoder must be one of {TEXT_ENCODERS}, got {self.text_encoder!r}")
        if self.width % self.num_heads:
            raise ValueError(f"width ({self.width}) must be divisible by num_heads ({self.num_heads})")
        if self.qformer_dim % 4 or self.qformer_dim % self.qformer_heads:
            raise ValueError(f"qformer_dim ({self.qformer_dim}) must be divisible by 4 and by qformer_heads "
                             f"({self.qformer_heads})")
        if not 0 <= self.encoder_timestep < self.backbone.num_train_timesteps:
            raise ValueError(f"encoder_timestep must be in [0, {self.backbone.num_train_timesteps}), got "
                             f"{self.encoder_timestep}")
        if self.feature_pool is not None and self.feature_pool < 1:
            raise ValueError(f"feature_pool must be >= 1 or None, got {self.feature_pool}")
        if self.moe_balance_weight < 0:
            raise ValueError(f"moe_balance_weight must be >= 0, got {self.moe_balance_weight}")

    @classmethod
    def paper(cls, **overrides) -> DiffuViewConfig:
        """The paper's policy: 8 MoE blocks of width 768, 4 experts top-2, To 2, chunk 10, DDIM 10, epsilon."""
        base = {"backbone": MultiViewModelConfig.paper(), "num_queries": 32, "qformer_dim": 384, "qformer_heads": 8}
        base.update(overrides)
        return cls(**base)

    @classmethod
    def quick(cls, **overrides) -> DiffuViewConfig:
        """CPU: 32x32 backbone (features pooled to <= 16x16), Q-Former 16 x 128, 4 MoE blocks of width 128,
        chunk 8 (Ta 6), x0 prediction (learns faster in short runs, as for DP3)."""
        base = {"horizon": 8, "n_obs_steps": 2, "n_action_steps": 6, "width": 128, "depth": 4, "num_heads": 4,
                    "prediction_type": "sample", "feature_pool": 16}
        base.update(overrides)
        return cls(**base)


# --------------------------------------------------------------------------------------------- pretrained backbone
def _run_config(path: str | Path) -> tuple[Path, dict]:
    path = Path(path)
    for candidate in (path / "config.json", path.parent.parent / "config.json"):  # run dir or its checkpoint
        if candidate.is_file():
            return candidate.parent, json.loads(candidate.read_text())
    meta = path / "meta.json"
    if meta.is_file():
        data = json.loads(meta.read_text()).get("config")
        if isinstance(data, Mapping):
            return path, dict(data)
    raise MissingInputError(f"no stage-1 config.json found for pretrained={str(path)!r} (expected a run dir of "
                            "recipes/diffuview_pretrain.py or one of its checkpoints/step_* dirs)")


def pretrained_backbone_config(path: str | Path) -> MultiViewModelConfig:
    """The ``MultiViewModelConfig`` a stage-1 run was trained with (its ``config.json`` field ``model``)."""
    _, data = _run_config(path)
    if "model" not in data or not isinstance(data["model"], Mapping):
        raise ValueError(f"the config of {path} has no 'model' section: is it a diffuview_pretrain run?")
    return MultiViewModelConfig(**data["model"])


def load_pretrained_backbone(path: str | Path, expected: MultiViewModelConfig):
    """Build the stage-1 ``MultiViewDiffusion`` and load its EMA weights; a different architecture is a
    ``ValueError`` naming the fields (set ``backbone`` from :func:`pretrained_backbone_config`)."""
    from agents.training.checkpoint import load_weights

    saved = pretrained_backbone_config(path)
    diff = {f.name: (getattr(saved, f.name), getattr(expected, f.name))
            for f in dataclasses.fields(saved) if getattr(saved, f.name) != getattr(expected, f.name)}
    if diff:
        lines = ", ".join(f"{k}: {a!r} in the pretrained run, {b!r} now" for k, (a, b) in diff.items())
        raise ValueError(f"pretrained backbone {path} differs from model.backbone ({lines}); the DiffuView recipe "
                         "copies it automatically; an ablation (e.g. use_plucker=False) needs its own pretraining")
    model = saved.build()
    load_weights(path, model, which="ema", agent=PRETRAIN_AGENT)
    return model


# --------------------------------------------------------------------------------------------- instruction
def instruction_embedding(instruction: str, kind: str = "minilm") -> torch.Tensor:
    """``[text_dim]`` embedding of one instruction (offline MiniLM, or the test-only hash encoder)."""
    from encoders.diffuview.text import make_text_encoder

    return make_text_encoder(kind).encode(instruction)[0]


# --------------------------------------------------------------------------------------------- builder
def make_diffuview_agent(cfg: DiffuViewConfig, shapes: Mapping[str, tuple[int, ...]], action_dim: int,
                         instruction: str | torch.Tensor | None) -> tuple[DiffusionPolicy, CompositeLoss]:
    """Build the DiffuView policy and its loss.

    Args:
        cfg: the settings; ``cfg.pretrained`` loads a stage-1 backbone, None trains it from scratch.
        shapes: per-step shapes ``{key: shape}``; needs ``pixels [H, W, 3]`` (one camera) and ``agent_pos [S]``
            when ``use_state``.
        action_dim: A.
        instruction: the task's instruction (embedded once here), a precomputed ``[text_dim]`` embedding, or None
            for a zero placeholder (only when the weights, which include the embedding, are loaded afterwards).
    Fit the normalisers afterwards: ``policy.fit_normalizers(demos.data)``.
    """
    pix = tuple(shapes.get("pixels", ()))
    if len(pix) != 3 or pix[-1] != 3:
        raise ValueError(f"DiffuView needs one camera's pixels [H, W, 3], got pixels shape {pix or 'missing'}")
    state_dim = None
    if cfg.use_state:
        if cfg.state_key not in shapes:
            raise KeyError(f"use_state needs {cfg.state_key!r} in the observations; have {sorted(shapes)}")
        state_dim = int(tuple(shapes[cfg.state_key])[-1])

    if isinstance(instruction, str):
        emb = instruction_embedding(instruction, cfg.text_encoder)
    elif instruction is None:
        emb = torch.zeros(cfg.text_dim)
    else:
        emb = torch.as_tensor(instruction, dtype=torch.float32).reshape(-1)
    if emb.numel() != cfg.text_dim:
        raise ValueError(f"instruction embedding has {emb.numel()} dims, model.text_dim is {cfg.text_dim}")

    if cfg.pretrained:
        backbone = load_pretrained_backbone(cfg.pretrained, cfg.backbone)
        log.info("DiffuView: UNet backbone loaded from %s", cfg.pretrained)
    else:
        backbone = cfg.backbone.build()
    freeze = bool(cfg.pretrained) if cfg.freeze_encoder is None else cfg.freeze_encoder
    unet_enc = DiffuViewUNetEncoder(backbone, timestep=cfg.encoder_timestep, use_target_slot=cfg.use_target_slot,
                                    freeze=freeze)
    qformer = FiLMQFormer(unet_enc.feature_channels, num_queries=cfg.num_queries, dim=cfg.qformer_dim,
                          num_layers=cfg.qformer_layers, num_heads=cfg.qformer_heads, text_dim=cfg.text_dim,
                          use_film=cfg.use_film)
    encoder = DiffuViewObservationEncoder(unet_enc, qformer, cfg.n_obs_steps, emb, state_dim, cfg.backbone.max_depth,
                                          cfg.state_key, cfg.feature_pool)
    net = MoETransformerNoiseNet(MoETransformerConfig(
        action_dim=action_dim, obs_dim=cfg.qformer_dim, lang_dim=cfg.text_dim, horizon=cfg.horizon,
        n_obs_steps=cfg.n_obs_steps, width=cfg.width, depth=cfg.depth, num_heads=cfg.num_heads,
        num_experts=cfg.num_experts, top_k=cfg.moe_top_k, causal=cfg.causal,
    ))
    head = TokenConditionMoENet(net)
    policy = DiffusionPolicy(
        encoder, head, action_dim, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps,
        num_train_timesteps=cfg.num_train_timesteps, num_inference_steps=cfg.num_inference_steps,
        prediction_type=cfg.prediction_type, beta_schedule=cfg.beta_schedule, clip_sample=cfg.clip_sample,
    )
    loss = CompositeLoss(DiffusionLoss(policy), [AuxiliaryLoss(MoEBalanceLoss(net), cfg.moe_balance_weight)])
    return policy, loss


@dataclass
class DiffuViewRunConfig(ImitationConfig):
    """One DiffuView policy run (``recipes/diffuview.py``): task, demos, training, evaluation and the model."""

    agent: str = "diffuview"
    model: DiffuViewConfig = field(default_factory=DiffuViewConfig.quick)


DATA_KEYS = ("agent_pos", *CAMERA_KEYS)
"""What DiffuView's demos record: the state and one camera's RGB-D with its matrices."""


def build_agent(model: DiffuViewConfig, shapes, action_dim: int, task: str | None = None) -> AgentParts:
    """The registry's builder: policy and loss, with ``task``'s instruction embedded once (None: a zero
    placeholder, for weights loaded afterwards)."""
    instruction = None
    if task is not None:
        from envs.tasks import get_task

        instruction = get_task(task).instruction  # == env.instruction; stored in the policy
    return policy_and_loss_parts(*make_diffuview_agent(model, shapes, action_dim, instruction))


def restore_agent(model: DiffuViewConfig, shapes, action_dim: int, task: str | None = None) -> AgentParts:
    """The builder of a saved run: the same network, no pretrained file and no text model (the checkpoint holds the
    backbone and the instruction embedding)."""
    return build_agent(replace(model, pretrained=None), shapes, action_dim, task=None)


AGENT = AgentSpec("diffuview", DiffuViewRunConfig, build_agent, DATA_KEYS, restore=restore_agent)
