"""Closed-loop evaluation with a TorchRL ``Collector``, and the multi-seed results summary.

``Evaluator(env_factory, cfg)(model, step)`` runs ``cfg.episodes`` episodes over ``cfg.n_envs`` env copies
(``SerialEnv``, or ``ParallelEnv`` with ``cfg.parallel``; a single env when ``n_envs == 1``) in waves::

    wave w:  copy j seeded with  cfg.seed + w * n_envs + j  ->  Collector batches of 25 frames per copy until
             every copy is done (reset at the start of the wave)  ->  each copy's episode = its frames up to its
             first ``done`` (the step limit, or its first success with ``cfg.end_at_success``)

so episode i always runs from seed ``cfg.seed + i``, whatever ``n_envs`` and ``parallel``. Under torchrun the
ranks split the waves (rank r runs waves r, r + W, ...) and every rank gets all the episodes back in episode order
(``all_gather_object``); only rank 0 writes the JSON file (wave 0, the video's, is always rank 0's). With
``cfg.backend == "ray"`` the episodes run in ``n_envs`` Ray actors instead, in contiguous chunks with the same
seeds (``agents.ray_evaluation``), possibly on other machines. Per episode:
``success`` (``success_rate``): with ``cfg.end_at_success`` (default) the episode ends at its first success
frame (``TerminateOnSuccess``), so this counts episodes that reach the goal; otherwise success at its last step
(then ``success_rate_last_step`` too). Also recorded: success at any step (``success_rate_any``), return and
length (up to the success frame when the episode ended there). The
seeding depends only on (cfg.seed, episodes), never on the policy or the number of workers, so every agent
evaluated with the same seed and episode count meets the same initial states. One GIF of the first episode is
saved per evaluation from ``pixels`` (``[H, W, 3]``, or ``[V, H, W, 3]`` tiled side by side) when the env
provides them.

``summarize_runs(run_dirs, out_dir, best_k)`` reads each run's ``evals.jsonl`` (written by the trainer) and
reports, per run and per (agent, task) across seeds, the final success rate and the mean of the best K
evaluations (DP3's protocol) as mean +- std, in ``results.json`` and ``results.md``.
"""
from __future__ import annotations

import functools
import json
import logging
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, InitTracker, SerialEnv, TransformedEnv

from agents.run_variants import variant_labels
from agents.training import distributed
from agents.training.config import EvalConfig
from common.env_workers import EnvWorkerHung, WatchedParallelEnv, dead_worker_error, worker_processes

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = ["Evaluator", "best_k_label", "evaluate_policy", "make_shifted_env", "metric_scale", "results_table",
           "summarize_runs"]

log = logging.getLogger(__name__)


def make_shifted_env(env_factory: Callable[[], EnvBase], azimuth_deg: float) -> EnvBase:
    """Build an env and orbit its (first) camera by ``azimuth_deg`` from the first reset on.

    Module-level (picklable through ``functools.partial``) so ``ParallelEnv`` workers can run it. The env must
    have ``set_camera_shift(azimuth_deg=...)`` (``envs.make_env`` envs do, through their ``TransformedEnv``).
    """
    env = env_factory()
    if not hasattr(env, "set_camera_shift"):
        env.close()
        raise AttributeError(f"{type(env).__name__} has no set_camera_shift(azimuth_deg=...); "
                             "camera-shift evaluation needs an env built by envs.make_env")
    env.set_camera_shift(azimuth_deg=azimuth_deg)
    return env


class _ConsecutiveSeeds(TransformedEnv):
    """One env copy of a batched env whose ``set_seed(s)`` hands ``s + 1`` on to the next copy.

    ``SerialEnv`` / ``ParallelEnv.set_seed(s)`` seed their copies in a chain, each with the seed the previous
    copy's ``set_seed`` returns; TorchRL's default is a hash of it, which made copy j's episodes depend on
    ``n_envs``. With this layer copy j gets ``s + j``: the seed a single env would get for the same episode.
    It also tells a ``VideoFrames`` transform the copy's seed (episode ``i`` is seed ``cfg.seed + i``) and hands its
    clips over through :meth:`take_video_frames` (``SerialEnv`` / ``ParallelEnv`` call it on every copy)."""

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        self.base_env.set_seed(seed, static_seed=True)
        if (frames := self._video_frames()) is not None:
            frames.start_seed(seed)
        return seed if seed is None or static_seed else seed + 1

    def _video_frames(self):
        from agents.video_frames import VideoFrames

        return next((t for t in self.transform if isinstance(t, VideoFrames)), None)

    def take_video_frames(self) -> dict[int, np.ndarray]:
        """``{seed: uint8 [T, h, w, 3]}`` recorded since the last call ({} without a ``VideoFrames``)."""
        frames = self._video_frames()
        return frames.take_frames() if frames is not None else {}


def _consecutive_seeds_env(env_factory: Callable[[], EnvBase], end_at_success: bool = False,
                           video: tuple[int, tuple[int, ...]] | None = None) -> EnvBase:
    """Module-level (picklable through ``functools.partial``) so ``ParallelEnv`` workers can build it; with
    ``end_at_success`` an episode terminates at its first success (``TerminateOnSuccess``); ``video = (size,
    seeds)`` records the episodes of those seeds at that size (``agents.video_frames.VideoFrames``)."""
    env = _ConsecutiveSeeds(env_factory(), auto_unwrap=False)  # keep the factory's env whole, layer on top
    if end_at_success:
        from envs.transforms import TerminateOnSuccess

        env.append_transform(TerminateOnSuccess())
    if video is not None:  # after TerminateOnSuccess: it sees the done that ends an episode at its success
        from agents.video_frames import VideoFrames

        env.append_transform(VideoFrames(*video))
    return env


def _with_init_tracker(env: EnvBase) -> EnvBase:
    """Add ``is_init`` (TorchRL's ``InitTracker``) unless the env has it: receding-horizon policies read it to
    restart their observation history and action queue at each episode start."""
    if "is_init" in env.observation_spec.keys(True, True):
        return env
    if isinstance(env, TransformedEnv):
        env.append_transform(InitTracker())
        return env
    return TransformedEnv(env, InitTracker())


class Evaluator:
    """Reusable evaluation: the env copies are built once (lazily) and kept between calls.

    Args:
        env_factory: zero-argument callable returning a TorchRL env whose steps carry ``success`` ``bool[1]``.
            Must be picklable for ``cfg.parallel`` (a module-level function or ``functools.partial``).
        cfg: the ``EvalConfig``.
        out_dir: where per-evaluation JSON files and GIFs go (nothing is written when None).
        policy_factory: turns the trained model into a policy the ``Collector`` can run (e.g. the receding-
            horizon wrapper); identity when None. The policy's ``reset()`` (if any) is called before each wave,
            and the envs carry ``is_init`` (an ``InitTracker`` is appended when missing).
        device: device of the policy (the envs stay on their own device).
        progress: a tqdm bar on stderr, updated after each wave (episodes done, successes so far).

    A ``ParallelEnv`` worker that dies mid-evaluation raises :class:`common.env_workers.EnvWorkerDied` naming it,
    one that hangs longer than ``cfg.step_timeout_s`` in a reset or step :class:`common.env_workers.EnvWorkerHung`;
    after any failure the env copies are dropped (and rebuilt by the next call).
    """

    def __init__(self, env_factory: Callable[[], EnvBase], cfg: EvalConfig, out_dir: str | Path | None = None,
                 policy_factory: Callable[[nn.Module], Any] | None = None,
                 device: str | torch.device | None = None, progress: bool = False) -> None:
        self.cfg = cfg
        self.progress = progress
        factory = (functools.partial(make_shifted_env, env_factory, cfg.camera_shift_deg)
                   if cfg.camera_shift_deg else env_factory)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.video_seeds = self._video_seeds(cfg) if cfg.save_video and self.out_dir is not None else ()
        video = (cfg.video_size, self.video_seeds) if self.video_seeds else None
        self.env_factory = functools.partial(_consecutive_seeds_env, factory, end_at_success=cfg.end_at_success,
                                             video=video)
        self.policy_factory = policy_factory
        self.device = torch.device(device) if device is not None else None
        self._env: EnvBase | None = None
        self._calls = 0
        self._ray = None  # eval.backend "ray": the Ray actors that run the episodes (agents.ray_evaluation)
        if cfg.backend == "ray":
            from agents.ray_evaluation import RayEpisodes

            self._ray = RayEpisodes(env_factory, cfg, policy_factory, video_seeds=self.video_seeds)

    @property
    def env(self) -> EnvBase:
        if self._env is None:
            n = self.cfg.n_envs
            # Always a batched env (even for one copy): policies then see the same [n_envs, ...] layout.
            if self.cfg.parallel and n > 1:
                self._env = WatchedParallelEnv(n, self.env_factory, mp_start_method="spawn",
                                               step_timeout_s=self.cfg.step_timeout_s)
            else:
                self._env = SerialEnv(n, self.env_factory)
            self._env = _with_init_tracker(self._env)
        return self._env

    def close(self) -> None:
        if self._ray is not None:
            self._ray.close()
        if self._env is not None and not self._env.is_closed:
            self._env.close()
        self._env = None

    def _discard_env(self) -> None:
        """Drop env copies a failure may have left half shut down (TorchRL's own shutdown may already have run)."""
        try:
            self.close()
        except Exception as err:  # noqa: BLE001 - the env is broken either way; the caller raises the cause
            log.debug("closing the failed evaluation env: %s", err)
        self._env = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------------------------
    def __call__(self, model: nn.Module, step: int | None = None) -> dict[str, Any]:
        """Evaluate ``model``; returns scalar metrics plus ``video`` (path or None) and ``per_episode``.

        ``seconds_per_episode`` is the wall time of one wave of rollouts (env steps + policy; video encoding
        excluded), i.e. per episode when ``n_envs`` is 1: the inference-time column of DP4's ablation.
        """
        from torchrl.collectors import Collector
        from tqdm.auto import tqdm

        if self._ray is not None:
            episodes, clips, seconds_per_episode = self._ray(model)
            self._calls += 1
            video = self._save_video(clips, episodes, step) if self.video_seeds else None
            return self._report(episodes, seconds_per_episode, video, step)
        cfg, env = self.cfg, self.env
        policy = self.policy_factory(model) if self.policy_factory is not None else model
        n, T = cfg.n_envs, cfg.max_steps
        chunk = min(T, self.CHUNK_FRAMES)
        batched = len(env.batch_size) > 0
        collector = Collector(env, policy, frames_per_batch=n * chunk, total_frames=-1, reset_at_each_iter=False,
                              policy_device=self.device, env_device=env.device, storing_device="cpu",
                              auto_register_policy_transforms=True, trust_policy=True)
        episodes: list[dict[str, Any]] = []
        clips: dict[int, np.ndarray] = {}  # seed -> frames of the episodes the video shows
        waves, rollout_s = cfg.episodes // n, 0.0
        my_waves = range(distributed.rank(), waves, distributed.world_size())  # all of them in one process
        what = "evaluation" if step is None else f"evaluation at step {step}"
        bar = tqdm(total=len(my_waves) * n, desc="eval" if step is None else f"eval step {step}", unit="ep",
                   disable=not (self.progress and distributed.is_main()), dynamic_ncols=True)
        workers = []
        try:
            iterator = iter(collector)
            for wave in my_waves:
                wave_seed = cfg.seed + wave * n  # copy j: wave_seed + j (see _ConsecutiveSeeds)
                collector.set_seed(wave_seed)
                workers = worker_processes(env)  # started by now; TorchRL drops its list when one dies
                collector.reset()
                if hasattr(policy, "reset"):
                    policy.reset()
                start = time.perf_counter()
                rollout = self._wave(iterator, n, T, chunk, batched)
                rollout_s += time.perf_counter() - start
                ends = self._episode_ends(rollout)
                for j in range(n):
                    episodes.append(self._episode_record(rollout[j], ends[j], wave, j, wave_seed,
                                                         end_at_success=cfg.end_at_success))
                if set(self.video_seeds) & set(range(wave_seed, wave_seed + n)):
                    for copy_clips in env.take_video_frames():
                        clips.update(copy_clips)
                bar.update(n)
                bar.set_postfix(success=f"{sum(e['success'] for e in episodes)}/{len(episodes)}")
        except EnvWorkerHung as err:
            self._discard_env()
            raise EnvWorkerHung(f"{what} (wave {len(episodes) // n + 1} of {waves}) stopped: {err} "
                                "(eval.step_timeout_s; raise it if the env is only slow)") from err
        except Exception as err:
            died = dead_worker_error(workers, f"{what} (wave {len(episodes) // n + 1} of {waves})")
            self._discard_env()
            if died is not None:
                raise died from err
            raise
        finally:
            bar.close()
            collector.shutdown(close_env=False)
            del collector
        self._calls += 1
        video = self._save_video(clips, episodes, step) if self.video_seeds and distributed.is_main() else None
        episodes, rollout_s = _gather_episodes(episodes, rollout_s)
        return self._report(episodes, rollout_s / waves, video, step)

    def _report(self, episodes: list[dict[str, Any]], seconds_per_episode: float, video: Path | None,
                step: int | None) -> dict[str, Any]:
        """The result of one evaluation from its per-episode records (episode order); written to ``out_dir``."""
        cfg = self.cfg
        result = {
            "success_rate": float(np.mean([e["success"] for e in episodes])),
            "success_rate_any": float(np.mean([e["success_any"] for e in episodes])),
            "return_mean": float(np.mean([e["return"] for e in episodes])),
            "episode_length_mean": float(np.mean([e["length"] for e in episodes])),
            "episodes": len(episodes),
            "seconds_per_episode": seconds_per_episode,
            "camera_shift_deg": float(cfg.camera_shift_deg),
            "video": str(video) if video is not None else None,
            "per_episode": episodes,
        }
        if not cfg.end_at_success:  # with end_at_success an episode has no step after its success to score
            result["success_rate_last_step"] = result["success_rate"]
        if self.out_dir is not None and distributed.is_main():
            self.out_dir.mkdir(parents=True, exist_ok=True)
            name = f"eval_step_{step:08d}.json" if step is not None else f"eval_{self._calls:04d}.json"
            (self.out_dir / name).write_text(json.dumps({"step": step, **result}, indent=2) + "\n")
        return result

    CHUNK_FRAMES = 25
    """frames per copy the collector steps before checking whether every copy's episode has ended."""

    @staticmethod
    def _wave(iterator, n: int, max_steps: int, chunk: int, batched: bool) -> TensorDictBase:
        """``[n, <= max_steps]`` frames of one wave: collector batches of ``chunk`` frames per copy until every
        copy has reached its first ``done`` (the step limit, or success with ``end_at_success``), so a solved
        episode costs about its steps to success instead of ``max_steps``."""
        parts, frames = [], 0
        while frames < max_steps:
            batch = next(iterator)
            parts.append(batch if batched else batch.unsqueeze(0))
            frames += chunk
            done = torch.cat([p.get(("next", "done")).reshape(n, -1) for p in parts], dim=1)
            if bool(done.any(dim=1).all()):
                break
        return torch.cat(parts, dim=1)[:, :max_steps]

    @staticmethod
    def _episode_ends(rollout: TensorDictBase) -> list[int]:
        """Index of each copy's first ``done`` frame (the last frame when the wave cut the episode). Our own, not
        TorchRL's ``split_trajectories``: only each copy's first episode counts, and that would split and pad the rest."""
        done = rollout.get(("next", "done")).reshape(rollout.shape[0], rollout.shape[1])
        ends = []
        for row in done:
            hits = torch.nonzero(row).flatten()
            ends.append(int(hits[0]) if len(hits) else row.numel() - 1)
        return ends

    @staticmethod
    def _episode_record(traj: TensorDictBase, end: int, wave: int, copy: int, wave_seed: int,
                        end_at_success: bool = True) -> dict[str, Any]:
        """One episode's outcome; with ``end_at_success`` the episode is cut at its first success frame (the env
        already ended it there when ``TerminateOnSuccess`` is on; this also cuts rollouts of envs without it).

        ``success`` is the episode's outcome under the config's definition, ``success_any`` success at some step.
        """
        key = ("next", "success")
        if key not in traj.keys(include_nested=True):
            raise KeyError("the env's steps carry no 'success' entry; evaluation needs success bool[1] per step "
                           f"(keys: {sorted(map(str, traj.keys(include_nested=True)))})")
        success = traj.get(key)[: end + 1].reshape(-1)
        hits = torch.nonzero(success).flatten()
        if end_at_success and len(hits):
            end = int(hits[0])
        reward = traj.get(("next", "reward"))[: end + 1]
        return {
            "wave": wave, "copy": copy, "wave_seed": wave_seed, "seed": wave_seed + copy,
            "success": bool(success[end]), "success_any": bool(len(hits)),
            "return": float(reward.sum()), "length": end + 1,
        }

    @staticmethod
    def _video_seeds(cfg: EvalConfig) -> tuple[int, ...]:
        """Seeds of the episodes the video shows: the first ``cfg.video_episodes`` of the waves the main process
        runs (all waves in one process; under torchrun rank 0's, the only rank that writes)."""
        n, waves = cfg.n_envs, cfg.episodes // cfg.n_envs
        seeds = [cfg.seed + w * n + j for w in range(0, waves, distributed.world_size()) for j in range(n)]
        return tuple(seeds[: cfg.video_episodes])

    def _save_video(self, clips: dict[int, np.ndarray], episodes: list[dict[str, Any]], step: int | None
                    ) -> Path | None:
        """The recorded episodes tiled in seed order (``agents.rollout_video``), each cut to its own length (the
        frames after a cut episode's last step are not part of it); None when the env gave no frames."""
        from agents.rollout_video import tile_episodes, write_video

        if not clips:
            if self._calls == 1:
                warnings.warn("eval.save_video is on but the env has no 'pixels' observation (nor, on MuJoCo, "
                              "'extrinsics' and 'intrinsics'); no video saved", stacklevel=3)
            return None
        by_seed = {e["seed"]: e for e in episodes}
        shown = [s for s in self.video_seeds if s in clips and s in by_seed]
        frames = [clips[s][: by_seed[s]["length"] + 1] for s in shown]
        tiled = tile_episodes(frames, [by_seed[s]["success"] for s in shown],
                              names=[f"ep {s - self.cfg.seed}" for s in shown])
        name = f"video_step_{step:08d}" if step is not None else f"video_{self._calls:04d}"
        return write_video(tiled, self.out_dir / name, fps=self.cfg.video_fps)


def _gather_episodes(episodes: list[dict[str, Any]], rollout_s: float) -> tuple[list[dict[str, Any]], float]:
    """Every rank's episode records in episode order (wave, then copy) and the ranks' summed rollout seconds; the
    inputs unchanged in one process."""
    if distributed.world_size() == 1:
        return episodes, rollout_s
    shares = distributed.gather_objects((episodes, rollout_s))
    merged = sorted((e for share, _ in shares for e in share), key=lambda e: (e["wave"], e["copy"]))
    return merged, sum(s for _, s in shares)


def evaluate_policy(model: nn.Module, env_factory: Callable[[], EnvBase], cfg: EvalConfig,
                    out_dir: str | Path | None = None, policy_factory=None, step: int | None = None,
                    device=None) -> dict[str, Any]:
    """One-off evaluation (builds and closes the envs); see :class:`Evaluator`."""
    with Evaluator(env_factory, cfg, out_dir, policy_factory, device) as ev:
        return ev(model, step=step)


# ---------------------------------------------------------------------------------------------------------------
# Summaries across evaluations and seeds
# ---------------------------------------------------------------------------------------------------------------

def _read_evals(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "evals.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} has no evals.jsonl (did the run evaluate?)")
    by_step: dict[int, dict] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            by_step[int(rec["step"])] = rec  # a resumed run may repeat a step: keep the latest record
    return [by_step[s] for s in sorted(by_step)]


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else 0.0


def summarize_runs(run_dirs: Iterable[str | Path], out_dir: str | Path | None = None, best_k: int = 5,
                   metric: str = "success_rate", group_keys: Sequence[str] = ("agent", "task")) -> dict[str, Any]:
    """Final and best-K-mean ``metric`` per run and per group across seeds; writes results.json / results.md.

    Each run dir needs ``evals.jsonl`` and ``config.json`` (the trainer writes both). A group is the tuple of
    ``group_keys`` read from the run config (dotted keys allowed, e.g. ``eval.camera_shift_deg``), split further
    into variants when its runs differ in another setting (``agents.run_variants``: each group's ``variant`` names
    them, ``""`` when its runs agree); the seed is ``train.seed``. Std is the sample std over seeds (0 for one seed). Wall time (demos + training +
    evaluation) comes from each run's ``run_summary.json`` when it has one.
    """
    if best_k < 1:
        raise ValueError(f"best_k must be >= 1, got {best_k}")
    runs, configs = [], []
    for rd in map(Path, run_dirs):
        cfg_path = rd / "config.json"
        if not cfg_path.exists():
            raise FileNotFoundError(f"{rd} has no config.json")
        cfg = json.loads(cfg_path.read_text())
        configs.append(cfg)
        evals = _read_evals(rd)
        if not evals or metric not in evals[-1]:
            raise KeyError(f"{rd}/evals.jsonl has no {metric!r}; keys: {sorted(evals[-1]) if evals else []}")
        values = [float(e[metric]) for e in evals if metric in e]
        k = min(best_k, len(values))
        run_summary = rd / "run_summary.json"  # written by run_imitation after training: wall-clock timings
        timings = json.loads(run_summary.read_text()).get("timings", {}) if run_summary.exists() else {}
        runs.append({
            "run_dir": str(rd),
            "group": {g: _dotted(cfg, g) for g in group_keys},
            "seed": _dotted(cfg, "train.seed"),
            "final": values[-1],
            "best_k_mean": float(np.mean(sorted(values)[-k:])),
            "best_k_used": k,
            "num_evals": len(values),
            "final_step": int(evals[-1]["step"]),
            "wall_s": float(sum(timings.values())) if timings else None,
        })
    by_keys: dict[tuple, list[int]] = {}
    for i, r in enumerate(runs):
        by_keys.setdefault(tuple(r["group"].values()), []).append(i)
    groups: dict[tuple, list[dict]] = {}  # a group's runs that differ in a setting are split into its variants
    for key, idx in by_keys.items():
        for i, label in zip(idx, variant_labels([configs[i] for i in idx])):
            runs[i]["variant"] = label
            groups.setdefault((*key, label), []).append(runs[i])
    summary = []
    for (*key, variant), members in groups.items():
        f_mean, f_std = _mean_std([m["final"] for m in members])
        b_mean, b_std = _mean_std([m["best_k_mean"] for m in members])
        walls = [m["wall_s"] for m in members if m["wall_s"] is not None]
        summary.append({
            **dict(zip(group_keys, key)), "variant": variant, "seeds": [m["seed"] for m in members],
            "final_mean": f_mean, "final_std": f_std, "best_k_mean": b_mean, "best_k_std": b_std,
            "per_seed_final": [m["final"] for m in members],
            "per_seed_best_k": [m["best_k_mean"] for m in members],
            "wall_min_mean": float(np.mean(walls)) / 60 if walls else None,
        })
    result = {"metric": metric, "best_k": best_k, "groups": summary, "runs": runs}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
        (out / "results.md").write_text(results_table(result) + "\n")
    return result


def metric_scale(metric: str) -> tuple[float, str]:
    """``(factor, unit)`` a metric is shown with: success rates in percent, ``seconds_*`` in seconds, anything
    else (returns, lengths) as stored without a unit."""
    if metric.startswith("success"):
        return 100.0, "%"
    if metric.startswith("seconds"):
        return 1.0, "s"
    return 1.0, ""


def best_k_label(result: Mapping[str, Any]) -> str:
    """``mean of best K`` for the K actually averaged: a run with fewer evaluations than ``best_k`` averages all
    it has, and the label then says so (e.g. ``mean of best 1 (of 3 asked; ...)``)."""
    k = result["best_k"]
    used = sorted({int(r["best_k_used"]) for r in result.get("runs", [])}) or [k]
    if used == [k]:
        return f"mean of best {k}"
    span = str(used[0]) if len(used) == 1 else f"{used[0]}-{used[-1]}"
    return f"mean of best {span} (of {k} asked; runs with fewer evaluations average all they have)"


def results_table(result: Mapping[str, Any]) -> str:
    """Markdown table of :func:`summarize_runs` output (success rates in percent, seconds in s, other metrics as
    stored; see :func:`metric_scale`)."""
    groups = result["groups"]
    if not groups:
        return "(no runs)"
    keys = [k for k in groups[0] if k not in _SUMMARY_FIELDS and k != "variant"]
    if any(g.get("variant") for g in groups):
        keys.append("variant")
    wall = any(g.get("wall_min_mean") is not None for g in groups)
    factor, unit_name = metric_scale(result["metric"])
    unit = f" ({unit_name})" if unit_name else ""
    header = [*keys, "seeds", f"final {result['metric']}{unit}", f"{best_k_label(result)}{unit}",
              f"per-seed final{unit}"]
    header += ["wall time per seed (min)"] if wall else []
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for g in groups:
        fmt = lambda x: f"{factor * x:.1f}"
        cells = [
            *(str(g.get(c, "")) for c in keys), str(len(g["seeds"])),
            f"{fmt(g['final_mean'])} ± {fmt(g['final_std'])}", f"{fmt(g['best_k_mean'])} ± {fmt(g['best_k_std'])}",
            ", ".join(fmt(v) for v in g["per_seed_final"]),
        ]
        if wall:
            cells.append("-" if g.get("wall_min_mean") is None else f"{g['wall_min_mean']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


_SUMMARY_FIELDS = {"seeds", "final_mean", "final_std", "best_k_mean", "best_k_std", "per_seed_final",
                   "per_seed_best_k", "wall_min_mean"}


def _dotted(cfg: Mapping[str, Any], key: str) -> Any:
    value: Any = cfg
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    return value
