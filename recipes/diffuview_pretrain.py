"""DiffuView stage 1: multi-view diffusion pretraining on random cameras over MetaWorld expert states.

    python recipes/diffuview_pretrain.py                                  # quick preset, CPU minutes
    python recipes/diffuview_pretrain.py --train.steps 2000 --data.num_states 400
    python recipes/diffuview_pretrain.py --task maniskill/PickCube-v1     # one task's states (any suite's expert)
    python recipes/diffuview_pretrain.py --preset paper --train.device cuda   # needs a local SD VAE
    python recipes/diffuview_pretrain.py --resume

Data flow::

    build_multiview_dataset(task) per task (cached memmap; V random cameras per replayed expert state)
        --split by demo episode--> train / held-out  --StepSeededBatches--> [B, V] view batches
        --Trainer(MultiViewDiffusionLoss)--> <run_dir>/checkpoints (EMA weights = the stage-2 backbone)
        --evaluate_cross_view on held-out states--> results.{json,md} (PSNR generated vs warp-only) + PNG grids

Stage 2 loads the backbone with ``recipes/diffuview_metaworld.py --model.pretrained <run_dir>``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

from agents.diffuview import PRETRAIN_AGENT
from agents.imitation import qualify_task
from agents.training import (
    EvalConfig,
    ExperimentConfig,
    RunLogger,
    StepSeededBatches,
    TrainConfig,
    Trainer,
    config_to_dict,
    parse_config,
    resolve_device,
    seed_everything,
)
from encoders.diffuview.model_config import MultiViewModelConfig, clip_depth


@dataclass
class PretrainDataConfig:
    """Which multi-view data is rendered (part of the data cache key, except ``cache_dir``)."""

    tasks: tuple[str, ...] = ("button-press-v3", "drawer-open-v3", "reach-v3")
    """MetaWorld tasks (bare names get ``metaworld/``); views of all of them are mixed in every batch."""
    num_states: int = 48
    """expert states per task."""
    views_per_state: int = 4
    image_size: tuple[int, int] = (32, 32)
    seed: int = 0
    holdout_fraction: float = 0.25
    """fraction of each task's demo episodes held out for the cross-view metric."""
    num_views: int | None = None
    """views per training sample (a random subset of the stored ones); None = all."""
    cache_dir: str | None = field(default=None, metadata={"fingerprint": False})
    """cache root; None = $RL4D_CACHE/demos or ~/.cache/rl4d/demos."""
    rebuild: bool = field(default=False, metadata={"fingerprint": False})
    """render the multi-view data again, replacing a cached copy (e.g. one reported as damaged)."""

    def __post_init__(self) -> None:
        self.tasks = tuple(self.tasks)
        self.image_size = tuple(int(s) for s in self.image_size)
        if not self.tasks:
            raise ValueError("data.tasks must name at least one task")
        if self.num_states < 2 or self.views_per_state < 2:
            raise ValueError(f"need data.num_states >= 2 and data.views_per_state >= 2, got {self.num_states}, "
                             f"{self.views_per_state}")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"data.holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if self.num_views is not None and not 2 <= self.num_views <= self.views_per_state:
            raise ValueError(f"data.num_views must be in [2, {self.views_per_state}] or None, got {self.num_views}")


@dataclass
class DiffuViewPretrainConfig(ExperimentConfig):
    agent: str = PRETRAIN_AGENT
    task: str = "metaworld/multi-task"
    """a label, unless it names a registered task (``maniskill/PickCube-v1``): then the data of that task alone
    (with ``data.tasks`` left at the quick default; else it must be one of ``data.tasks``)."""
    run_dir: str = field(default="auto", metadata={"fingerprint": False})
    """output folder; ``auto`` = ``runs/diffuview_pretrain/seed<S>``."""
    model: MultiViewModelConfig = field(default_factory=MultiViewModelConfig.quick)
    data: PretrainDataConfig = field(default_factory=PretrainDataConfig)
    eval_states: int = field(default=4, metadata={"fingerprint": False})
    """held-out states per task for the cross-view metric and the PNG grids."""
    eval_sample_steps: int = field(default=20, metadata={"fingerprint": False})
    """DDIM steps when generating held-out target views."""
    eval_sources: tuple[int, ...] = field(default=(1, 2), metadata={"fingerprint": False})
    """numbers of source views N reported in the results table (each < views per sample)."""
    eval_only: bool = field(default=False, metadata={"fingerprint": False})
    """skip training: write the results table and grids for the newest checkpoint in run_dir (its EMA weights)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.eval_sources = tuple(int(n) for n in self.eval_sources)
        v = self.data.num_views or self.data.views_per_state
        bad = [n for n in self.eval_sources if not 1 <= n < v]
        if bad:
            raise ValueError(f"eval_sources {bad} must be in [1, {v - 1}] (views per sample - 1)")
        if self.eval_states < 1 or self.eval_sample_steps < 1:
            raise ValueError("eval_states and eval_sample_steps must be >= 1")


def quick() -> DiffuViewPretrainConfig:
    """CPU minutes: 3 tasks x 48 states x 4 views at 32x32, 200 steps of batch 4 (~2-4 s/step, 1 thread)."""
    return DiffuViewPretrainConfig(
        train=TrainConfig(steps=200, batch_size=4, lr=1e-3, warmup_steps=20, weight_decay=1e-4, eval_every=100,
                          checkpoint_every=100, log_every=25),
        eval=EvalConfig(episodes=1, save_video=False),
    )


def paper() -> DiffuViewPretrainConfig:
    """GPU: 8 views per state (N drawn 1..3), SD VAE latents of 256x256 renders, 10 MetaWorld tasks."""
    tasks = ("button-press-v3", "drawer-open-v3", "reach-v3", "pick-place-v3", "door-open-v3", "push-v3",
             "window-open-v3", "peg-insert-side-v3", "assembly-v3", "hammer-v3")
    return DiffuViewPretrainConfig(
        model=MultiViewModelConfig.paper(),
        data=PretrainDataConfig(tasks=tasks, num_states=1000, views_per_state=8, image_size=(256, 256),
                                holdout_fraction=0.1),
        train=TrainConfig(steps=100_000, batch_size=32, lr=1e-4, warmup_steps=1000, eval_every=10_000,
                          checkpoint_every=5000),
        eval=EvalConfig(episodes=1, save_video=False), eval_states=8,
    )


# ------------------------------------------------------------------------------------------------------- data
def load_datasets(cfg: DiffuViewPretrainConfig, progress: bool = True) -> list[tuple[str, object, object]]:
    """``[(task, train, holdout)]``: one cached ``MultiViewDataset`` per task, split by demo episode."""
    from envs.multiview_data import build_multiview_dataset

    out = []
    for task in cfg.data.tasks:
        task = qualify_task(task, "metaworld")
        ds = build_multiview_dataset(task, num_states=cfg.data.num_states, views_per_state=cfg.data.views_per_state,
                                     image_size=cfg.data.image_size, seed=cfg.data.seed,
                                     cache_dir=cfg.data.cache_dir, rebuild=cfg.data.rebuild, progress=progress)
        train, hold = ds.split(holdout_fraction=cfg.data.holdout_fraction, seed=cfg.data.seed)
        if len(train) == 0 or len(hold) == 0:
            raise ValueError(f"{task}: split gave {len(train)} train / {len(hold)} held-out states; "
                             "use more data.num_states")
        out.append((task, train, hold))
    return out


def _prepare(batch, max_depth: float):
    batch.set("depth", clip_depth(batch.get("depth"), max_depth))
    return batch


def mixed_batch(parts, batch_size: int, generator: torch.Generator, num_views, max_depth: float, device):
    """A ``[B, V]`` batch whose samples come from the datasets in ``parts`` (uniformly), all randomness from
    ``generator`` (so batch i is a pure function of (seed, i): exact resume)."""
    counts = torch.bincount(torch.randint(len(parts), (batch_size,), generator=generator), minlength=len(parts))
    pieces = [ds.sample_batch(int(c), generator=generator, num_views=num_views, device=device)
              for ds, c in zip(parts, counts.tolist()) if c > 0]
    return _prepare(torch.cat(pieces, 0), max_depth)


def heldout_batch(datasets, cfg: DiffuViewPretrainConfig, device):
    """Fixed held-out states (``eval_states`` per task), all stored views."""
    pieces = []
    for i, (_, _, hold) in enumerate(datasets):
        g = torch.Generator().manual_seed(10_000 + cfg.data.seed * 97 + i)
        pieces.append(hold.sample_batch(cfg.eval_states, generator=g, num_views=cfg.data.num_views, device=device))
    return _prepare(torch.cat(pieces, 0), cfg.model.max_depth)


# ------------------------------------------------------------------------------------------------------- outputs
@torch.no_grad()
def save_grid(model, batch, num_sources: int, path: Path, steps: int, seed: int = 0, max_rows: int = 8) -> Path:
    """Labelled PNG: one row per held-out state: sources | warp-only | generated | true target (first target view),
    with the L1 of warp-only and generated against the true target under each tile."""
    from world_models.preview_figure import save_preview_figure

    rows = min(max_rows, batch.batch_size[0])
    b = batch[:rows]
    src = {k: b[k][:, :num_sources] for k in ("rgb", "depth", "intrinsics", "extrinsics")}
    tgt = {k: b[k][:, num_sources:num_sources + 1] for k in ("rgb", "depth", "intrinsics", "extrinsics")}
    generated = model.sample(src, tgt, steps=steps, generator=torch.Generator().manual_seed(seed))[:, 0]
    warped = model.warp_baseline(src, tgt)[:, 0]
    truth = model.resize_images(tgt["rgb"])[:, 0]
    sources = model.resize_images(src["rgb"])  # [R, N, 3, H, W]
    names = [f"source {i + 1}" for i in range(num_sources)] + ["warp only", "generated", "true target"]
    images = [sources[:, i] for i in range(num_sources)] + [warped, generated, truth]
    samples = [{n: img[r].clamp(0, 1).movedim(0, -1).cpu().numpy() for n, img in zip(names, images)}
               for r in range(rows)]
    return save_preview_figure(samples, names, path, pairs={"warp only": "true target", "generated": "true target"},
                               title=f"DiffuView pretraining: {num_sources} source view(s) -> target view")


def cross_view_table(model, batch, sources, steps: int) -> list[dict]:
    from encoders.diffuview.pretraining import evaluate_cross_view

    rows = []
    for n in sources:
        m = evaluate_cross_view(model, batch.to_dict() if hasattr(batch, "to_dict") else batch, num_sources=n,
                                steps=steps, seed=0)
        rows.append({"num_sources": n, **m, "gain_db": m["psnr_diffusion"] - m["psnr_warp"]})
    return rows


def markdown_table(rows: list[dict], header: str) -> str:
    lines = [header, "", "| N sources | PSNR generated (dB) | PSNR warp-only (dB) | gain (dB) |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['num_sources']} | {r['psnr_diffusion']:.2f} | {r['psnr_warp']:.2f} | "
                     f"{r['gain_db']:+.2f} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------------- main
def resolve(cfg: DiffuViewPretrainConfig) -> DiffuViewPretrainConfig:
    """``--task <registered task>`` (e.g. ``maniskill/PickCube-v1``) pretrains on that task alone when
    ``data.tasks`` is left at its default; the default ``task`` is only a label."""
    from envs.tasks import UnknownTaskError, get_task

    try:
        get_task(cfg.task)
    except UnknownTaskError:
        pass
    else:
        if cfg.data.tasks == PretrainDataConfig().tasks:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, tasks=(cfg.task,)))
        elif cfg.task not in [qualify_task(t, "metaworld") for t in cfg.data.tasks]:
            from agents.training.user_errors import ConfigError

            raise ConfigError(f"--task {cfg.task} is not one of --data.tasks {list(cfg.data.tasks)}; pass one of "
                              "them (or only one of the two flags)")
    if cfg.run_dir == "auto":
        cfg = dataclasses.replace(cfg, run_dir=f"runs/{cfg.agent}/seed{cfg.train.seed}")
    return cfg


def main(argv=None) -> dict:
    from agents.training.run_dir import claim_run_dir, hold_run_dir_lock

    cfg = resolve(parse_config(DiffuViewPretrainConfig, {"quick": quick, "paper": paper}, argv,
                               default_preset="quick"))
    if resolve_device(cfg.train.device).type == "cpu":
        torch.set_num_threads(1)  # CONVENTIONS.md: small ops are slower with two threads on the shared cores
    if cfg.eval_only:  # reads the checkpoints, writes only the tables and grids
        guard = hold_run_dir_lock(cfg.run_dir)
    else:
        guard = claim_run_dir(cfg.run_dir, agent=cfg.agent, config=cfg, resume=cfg.train.resume,
                              overwrite=cfg.train.overwrite)
    with guard:
        return _pretrain(cfg)


def _pretrain(cfg: DiffuViewPretrainConfig) -> dict:
    seed_everything(cfg.train.seed)
    run_dir = Path(cfg.run_dir)
    device = resolve_device(cfg.train.device)
    t0 = time.perf_counter()
    datasets = load_datasets(cfg, progress=cfg.train.progress_bar)
    data_s = time.perf_counter() - t0

    from encoders.diffuview.pretraining import MultiViewDiffusionLoss

    model = cfg.model.build()
    loss = MultiViewDiffusionLoss(model)
    train_parts = [tr for _, tr, _ in datasets]
    bs, nv, max_depth = cfg.train.batch_size, cfg.data.num_views, cfg.model.max_depth
    batches = StepSeededBatches(lambda g: mixed_batch(train_parts, bs, g, nv, max_depth, device),
                                seed=cfg.train.seed)
    held = heldout_batch(datasets, cfg, device)

    def evaluate(ema_model, step=None) -> dict:
        rows = cross_view_table(ema_model, held, cfg.eval_sources[:1], cfg.eval_sample_steps)
        return {f"{k}_n{rows[0]['num_sources']}": v for k, v in rows[0].items() if k.startswith(("psnr", "gain"))}

    t0 = time.perf_counter()
    if cfg.eval_only:
        from agents.training.checkpoint import load_weights

        ema = model.to(device).eval()
        meta = load_weights(run_dir, ema, which="ema", agent=cfg.agent)
        step, fit = int(meta["step"]), {}
        print(f"[rl4d] eval_only: EMA weights of step {step} from {run_dir}/checkpoints")
    else:
        logger = RunLogger(run_dir, cfg.wandb, config=config_to_dict(cfg))
        try:
            trainer = Trainer(model, loss, batches, cfg.train, run_dir, evaluate=evaluate, logger=logger,
                              agent=cfg.agent, config=cfg)
            fit = trainer.fit()
        finally:
            logger.close()
        ema, step = trainer.ema_model, trainer.step
    train_s = time.perf_counter() - t0

    rows = cross_view_table(ema, held, cfg.eval_sources, cfg.eval_sample_steps)
    grids = [str(save_grid(ema, held, n, run_dir / f"grid_n{n}.png", cfg.eval_sample_steps))
             for n in cfg.eval_sources]
    result = {
        "agent": cfg.agent, "tasks": [t for t, _, _ in datasets], "steps": step,
        "heldout_states": int(held.batch_size[0]), "views_per_sample": int(held.batch_size[1]),
        "sample_steps": cfg.eval_sample_steps, "cross_view": rows, "grids": grids,
        "final_loss": {k: v for k, v in fit.items() if isinstance(v, (int, float))},
        "timings": {"data_s": data_s, "train_s": train_s},
        "checkpoint": str(run_dir / "checkpoints"),
    }
    (run_dir / "results.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    header = (f"DiffuView pretraining, {step} steps, {result['heldout_states']} held-out states x "
              f"{result['views_per_sample']} views ({', '.join(result['tasks'])}), DDIM {cfg.eval_sample_steps}; "
              "grids: sources | warp-only | generated | true")
    table = markdown_table(rows, header)
    (run_dir / "results.md").write_text(table)
    print(table)
    print(f"[rl4d] data {data_s:.0f} s, training {train_s:.0f} s; backbone weights in {run_dir}/checkpoints "
          f"(use --model.pretrained {run_dir})")
    return result


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
