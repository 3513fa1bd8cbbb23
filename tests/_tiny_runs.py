"""Command lines of tiny recipe runs (seconds each), one place for every test that trains a recipe end to end."""

from __future__ import annotations

from pathlib import Path


def tiny_recipe_args(run_dir: Path | None, task: str = "reach-v3", demos: int = 2, image: int = 40, steps: int = 4,
                     batch: int = 8, eval_steps: int = 12, episodes: int = 1) -> list[str]:
    """Arguments of a recipe run with ``demos`` expert demos, ``steps`` training steps (a checkpoint every 2) and one
    ``eval_steps``-step evaluation of ``episodes`` episodes at the end; no wandb, one torch thread. ``run_dir`` None
    leaves it out."""
    args = [
        "--task", task, "--data.num_demos", str(demos), "--data.image_size", str(image), str(image),
        "--data.num_points", "64", "--train.steps", str(steps), "--train.warmup_steps", "1",
        "--train.batch_size", str(batch), "--train.eval_every", "0", "--train.checkpoint_every", "2",
        "--train.progress_bar", "False", "--train.num_threads", "1", "--eval.episodes", str(episodes), "--eval.best_k", "1",
        "--eval.max_steps", str(eval_steps), "--wandb.mode", "disabled",
    ]
    return args if run_dir is None else ["--run_dir", str(run_dir), *args]
