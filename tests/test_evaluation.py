"""Evaluation on a real MetaWorld env (Collector over env copies), videos, fixed episode seeds, summaries."""
from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.transforms import Transform

from agents.evaluation import Evaluator, evaluate_policy, summarize_runs
from agents.training import EvalConfig
from envs import get_sim, make_env

torch.set_num_threads(1)
TASK = "metaworld/reach-v3"


def _factory(pixels=True):
    obs = ("agent_pos", "pixels") if pixels else ("agent_pos",)
    return functools.partial(make_env, TASK, observations=obs, image_size=(32, 32))


def _policy(scale: float):
    lin = torch.nn.Linear(4, 4)
    torch.nn.init.constant_(lin.weight, scale)
    torch.nn.init.zeros_(lin.bias)
    return TensorDictModule(lin, in_keys=["agent_pos"], out_keys=["action"])


def test_evaluator_success_rates_video_and_json(tmp_path):
    cfg = EvalConfig(episodes=4, n_envs=2, max_steps=12)
    with Evaluator(_factory(), cfg, out_dir=tmp_path) as ev:
        res = ev(_policy(0.0), step=7)
    assert 0.0 <= res["success_rate"] <= 1.0 and 0.0 <= res["success_rate_any"] <= 1.0
    assert res["success_rate"] == res["success_rate_any"]  # episodes end at success (eval.end_at_success)
    assert "success_rate_last_step" not in res  # no step after a success to score
    assert res["episodes"] == 4 and len(res["per_episode"]) == 4
    assert 0.0 < res["seconds_per_episode"] < 60.0  # two waves of two 12-step episodes
    assert all(e["length"] == 12 for e in res["per_episode"])
    assert res["video"].endswith("video_step_00000007.mp4") and os.path.getsize(res["video"]) > 0
    import imageio.v3 as iio

    frames = iio.imread(res["video"], index=None)
    assert frames.shape[0] == 13  # 12 steps + the initial frame
    assert frames.shape[1:3] == (512, 512)  # eval.video_episodes 4 tiled 2 x 2 at eval.video_size 256
    saved = json.loads((tmp_path / "eval_step_00000007.json").read_text())
    assert saved["step"] == 7 and saved["success_rate"] == res["success_rate"]


@pytest.mark.parametrize("end_at_success", [True, False])
def test_an_episode_that_succeeds_and_undoes_it_counts_by_the_configured_definition(end_at_success):
    """Success at frames 3-4, lost again by frame 7 (as MetaWorld's scripted policies often do)."""
    from tensordict import TensorDict

    success = torch.tensor([0, 0, 0, 1, 1, 0, 0, 0], dtype=torch.bool).unsqueeze(-1)
    traj = TensorDict({"next": {"success": success, "reward": torch.ones(8, 1),
                                "done": torch.zeros(8, 1, dtype=torch.bool)}}, batch_size=[8])
    rec = Evaluator._episode_record(traj, end=7, wave=0, copy=1, wave_seed=50, end_at_success=end_at_success)
    assert rec["seed"] == 51 and rec["success_any"]
    if end_at_success:
        assert rec["success"] and rec["length"] == 4 and rec["return"] == 4.0  # cut at the first success
    else:
        assert not rec["success"] and rec["length"] == 8 and rec["return"] == 8.0


class _SucceedAfter(Transform):
    """Reports success from the k-th step of each episode on (and counts every step it sees)."""

    def __init__(self, k: int) -> None:
        super().__init__()
        self.k, self.t, self.steps = k, 0, 0

    def _step(self, tensordict, next_tensordict):
        self.t += 1
        self.steps += 1
        next_tensordict.set("success", torch.full_like(next_tensordict.get("success"), self.t >= self.k))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        self.t = 0
        return tensordict_reset


def _succeeding_env(k: int, counters: list):
    env = make_env(TASK, observations=("agent_pos",))
    counter = _SucceedAfter(k)
    counters.append(counter)
    env.append_transform(counter)
    return env


@pytest.mark.parametrize("end_at_success", [True, False])
def test_episodes_stop_at_success_and_the_rollout_with_them(end_at_success):
    counters = []
    cfg = EvalConfig(episodes=4, n_envs=2, max_steps=60, save_video=False, end_at_success=end_at_success)
    with Evaluator(functools.partial(_succeeding_env, 6, counters), cfg) as ev:
        res = ev(_policy(0.0))
    lengths = [e["length"] for e in res["per_episode"]]
    assert res["success_rate"] == 1.0
    steps = sum(c.steps for c in counters)
    if end_at_success:
        assert lengths == [6] * 4 and res["episode_length_mean"] == 6
        assert steps <= 4 * Evaluator.CHUNK_FRAMES < 4 * 60  # the collector stopped after one batch per wave
    else:
        assert lengths == [60] * 4 and res["success_rate_last_step"] == 1.0 and steps >= 4 * 60


def test_episodes_are_the_same_for_different_policies(tmp_path):
    """Episode seeds depend only on the eval seeds, not on what the policy did in earlier waves."""
    cfg = EvalConfig(episodes=2, n_envs=1, max_steps=5, save_video=False)
    starts = []
    for scale in (0.0, 0.7):
        with Evaluator(_factory(pixels=False), cfg) as ev:
            firsts = []
            orig = ev._episode_record

            def record(traj, end, wave, copy, seed, _orig=orig, _firsts=firsts, **kw):
                _firsts.append(get_sim(ev.env.base_env._envs[0]).episode_seed)  # what the simulator was reset with
                return _orig(traj, end, wave, copy, seed, **kw)

            ev._episode_record = record
            ev(_policy(scale))
        starts.append(firsts)
    assert starts[0] == starts[1]
    assert starts[0][0] != starts[0][1]  # the two episodes differ from each other


def test_episode_i_runs_from_seed_plus_i_whatever_n_envs():
    """Episode i is reset from seed eval.seed + i with one env copy or two: the same initial states (simulator
    episode seeds and first frames) and hence results that do not depend on the worker count."""
    import numpy as np

    seen = {}
    for n_envs in (1, 2):
        cfg = EvalConfig(episodes=4, n_envs=n_envs, max_steps=2, save_video=False, seed=123)
        with Evaluator(_factory(), cfg) as ev:
            starts = []
            orig = ev._episode_record

            def record(traj, end, wave, copy, seed, _orig=orig, _starts=starts, _ev=ev, **kw):
                sim = get_sim(_ev.env.base_env._envs[copy])  # no copy finished its episode: still its first
                _starts.append((sim.episode_seed, traj.get("pixels")[0].clone()))
                return _orig(traj, end, wave, copy, seed, **kw)

            ev._episode_record = record
            res = ev(_policy(0.0))
        assert [e["seed"] for e in res["per_episode"]] == [123, 124, 125, 126]
        seen[n_envs] = starts
    # the single env's episode i draws its simulator seed from a generator seeded with eval.seed + i
    expected = [int(np.random.default_rng(123 + i).integers(0, 2**31 - 1)) for i in range(4)]
    assert [s for s, _ in seen[1]] == expected == [s for s, _ in seen[2]]
    for (_, a), (_, b) in zip(seen[1], seen[2]):
        assert torch.equal(a, b)
    assert not torch.equal(seen[1][0][1], seen[1][1][1])  # the first frames show the episodes' different goals


@pytest.mark.slow
def test_parallel_workers_see_the_single_envs_episodes():
    """The same with spawned ParallelEnv workers (whose simulators are out of reach): equal first frames."""
    firsts = {}
    for parallel in (False, True):
        cfg = EvalConfig(episodes=2, n_envs=1 if not parallel else 2, parallel=parallel, max_steps=2,
                         save_video=False, seed=7)
        with Evaluator(_factory(), cfg) as ev:
            frames = []
            orig = ev._episode_record

            def record(traj, end, wave, copy, seed, _orig=orig, _frames=frames, **kw):
                _frames.append(traj.get("pixels")[0].clone())
                return _orig(traj, end, wave, copy, seed, **kw)

            ev._episode_record = record
            ev(_policy(0.0))
        firsts[parallel] = frames
    assert all(torch.equal(a, b) for a, b in zip(firsts[False], firsts[True]))
    assert not torch.equal(*firsts[False])  # and the two episodes start differently


def test_camera_shift_changes_the_video(tmp_path):
    base = evaluate_policy(_policy(0.0), _factory(), EvalConfig(episodes=1, max_steps=2), out_dir=tmp_path / "a")
    shifted = evaluate_policy(_policy(0.0), _factory(), EvalConfig(episodes=1, max_steps=2, camera_shift_deg=30.0),
                              out_dir=tmp_path / "b")
    import imageio.v3 as iio

    a, b = iio.imread(base["video"], index=None), iio.imread(shifted["video"], index=None)
    assert shifted["camera_shift_deg"] == 30.0 and a.shape == b.shape and (a != b).any()


def test_missing_success_key_is_a_clear_error():
    from torchrl.envs import TransformedEnv
    from torchrl.envs.transforms import ExcludeTransform

    factory = lambda: TransformedEnv(_factory(pixels=False)(), ExcludeTransform("success"))
    with pytest.raises(KeyError, match="success"):
        evaluate_policy(_policy(0.0), factory, EvalConfig(episodes=1, max_steps=2, save_video=False))


def _fake_run(root, name, agent, seed, rates):
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"agent": agent, "task": TASK, "train": {"seed": seed}}))
    lines = [json.dumps({"step": 10 * (i + 1), "success_rate": r}) for i, r in enumerate(rates)]
    lines.append(json.dumps({"step": 10 * len(rates), "success_rate": rates[-1]}))  # a resumed duplicate
    (d / "evals.jsonl").write_text("\n".join(lines) + "\n")
    return d


def test_summarize_runs_final_and_best_k_across_seeds(tmp_path):
    runs = [_fake_run(tmp_path, "a0", "dp3", 0, [0.2, 0.9, 0.6]),
            _fake_run(tmp_path, "a1", "dp3", 1, [0.4, 0.5, 0.8]),
            _fake_run(tmp_path, "b0", "dp", 0, [0.1, 0.3, 0.2])]
    res = summarize_runs(runs, out_dir=tmp_path / "out", best_k=2)
    groups = {g["agent"]: g for g in res["groups"]}
    assert groups["dp3"]["final_mean"] == pytest.approx(0.7)
    assert groups["dp3"]["final_std"] == pytest.approx(0.1414213, rel=1e-5)
    assert groups["dp3"]["best_k_mean"] == pytest.approx((0.75 + 0.65) / 2)
    assert groups["dp"]["seeds"] == [0] and groups["dp"]["final_std"] == 0.0
    assert res["runs"][0]["num_evals"] == 3
    table = (tmp_path / "out" / "results.md").read_text()
    assert "| dp3 |" in table and "70.0 ± 14.1" in table and "mean of best 2" in table
    assert json.loads((tmp_path / "out" / "results.json").read_text())["best_k"] == 2


def test_summarize_runs_reports_wall_time_when_runs_have_it(tmp_path):
    a = _fake_run(tmp_path, "a0", "dp3", 0, [0.5])
    b = _fake_run(tmp_path, "a1", "dp3", 1, [0.7])
    for d, secs in ((a, 600.0), (b, 1200.0)):
        (d / "run_summary.json").write_text(json.dumps({"timings": {"demos_s": 60.0, "train_and_eval_s": secs - 60}}))
    res = summarize_runs([a, b], out_dir=tmp_path / "out", best_k=1)
    assert res["runs"][1]["wall_s"] == pytest.approx(1200.0)
    assert res["groups"][0]["wall_min_mean"] == pytest.approx(15.0)
    table = (tmp_path / "out" / "results.md").read_text()
    assert "wall time per seed (min)" in table and "| 15.0 |" in table
    bare = summarize_runs([_fake_run(tmp_path, "c0", "dp", 0, [0.1])], best_k=1)
    assert bare["groups"][0]["wall_min_mean"] is None


def test_trainer_and_evaluator_together(tmp_path):
    from _training_toys import ToyLoss, ToyModel, make_batches, small_train_config

    from agents.training import Trainer

    model = ToyModel()
    cfg = small_train_config(steps=4, warmup_steps=0, eval_every=2)
    ev = Evaluator(_factory(pixels=False), EvalConfig(episodes=1, max_steps=3, save_video=False),
                   policy_factory=lambda m: _policy(0.0))
    trainer = Trainer(model, ToyLoss(model), make_batches(0), cfg, tmp_path / "r", evaluate=ev, agent="toy")
    trainer.fit()
    ev.close()
    (tmp_path / "r" / "config.json").write_text(json.dumps({"agent": "toy", "task": TASK, "train": {"seed": 0}}))
    res = summarize_runs([tmp_path / "r"], best_k=5)
    assert res["runs"][0]["num_evals"] == 2 and 0.0 <= res["groups"][0]["final_mean"] <= 1.0


def test_receding_horizon_policy_runs_in_the_evaluator(tmp_path):
    """The project's RecedingHorizonPolicy (needs is_init, which the Evaluator adds) with a fake predictor."""
    from agents.receding_horizon import RecedingHorizonPolicy

    calls = []

    def predictor(obs):  # {key: [M, To, 4]} -> [M, Tp=4, 4]
        calls.append(obs["agent_pos"].shape)
        return torch.zeros(obs["agent_pos"].shape[0], 4, 4)

    policy = RecedingHorizonPolicy(predictor, ["agent_pos"], n_obs_steps=2, n_action_steps=3)
    res = evaluate_policy(torch.nn.Identity(), _factory(pixels=False),
                          EvalConfig(episodes=2, n_envs=2, max_steps=6, save_video=False),
                          policy_factory=lambda m: policy)
    assert res["episodes"] == 2 and all(e["length"] == 6 for e in res["per_episode"])
    # plans at steps 0 and 3 (Ta=3) for both copies at once, plus the Collector's one-off spec probe
    assert 2 <= len(calls) <= 3 and calls[-1] == (2, 2, 4)  # [n_envs, To, agent_pos]


def test_results_table_cli_writes_table_and_plot(tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
    from results_table import main as results_main

    runs = [_fake_run(tmp_path, f"r{s}", agent, s, [0.2 * s, 0.1 + 0.2 * s]) for s in (0, 1) for agent in ("dp3",)]
    runs.append(_fake_run(tmp_path, "d0", "dp", 0, [0.0, 0.05]))
    res = results_main([str(r) for r in runs] + ["--best_k", "1", "--out_dir", str(tmp_path / "out"),
                                                 "--plot", str(tmp_path / "out" / "bars.png")])
    assert {g["agent"] for g in res["groups"]} == {"dp3", "dp"}
    assert (tmp_path / "out" / "results.md").exists() and (tmp_path / "out" / "bars.png").stat().st_size > 1000
    assert "| dp3 |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no evals.jsonl"):
        results_main([str(tmp_path / "nowhere")])


def test_results_table_cli_groups_by_a_config_key_and_prints_returns_as_they_are(tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
    from results_table import main as results_main

    runs = []
    for wm, ret in (("none", -150.0), ("rgbd", -120.0)):
        d = tmp_path / wm
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"agent": "dp4", "task": TASK, "train": {"seed": 0},
                                                   "model": {"world_model": wm}}))
        (d / "evals.jsonl").write_text(json.dumps({"step": 5, "success_rate": 0.0, "return_mean": ret}) + "\n")
        runs.append(str(d))
    res = results_main(runs + ["--best_k", "1", "--metric", "return_mean",
                               "--group_by", "agent", "model.world_model"])
    assert {g["model.world_model"]: g["final_mean"] for g in res["groups"]} == {"none": -150.0, "rgbd": -120.0}
    out = capsys.readouterr().out
    assert "| dp4 | rgbd | 1 | -120.0 ± 0.0 |" in out and "(%)" not in out
    with pytest.raises(SystemExit, match="must include both"):
        results_main(runs + ["--group_by", "model.world_model", "--plot", str(tmp_path / "bars.png")])
