"""SAC state experts for dm_control (``recipes/train_state_expert.py``, ``envs/experts/dmc_learned.py``) on the real
simulator at tiny sizes: a short training run writes an expert that loads and drives rl4d's ``DMCSim``; the
observation rebuilt from the privileged physics equals TorchRL's ``DMControlEnv`` observation; a damaged or
mismatching cache and an unknown task are one clear error."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from envs.cache_files import DamagedCacheError, MissingCacheFileError
from envs.experts.dmc_learned import (
    ACTOR_FILE,
    EXPERT_CONFIGS,
    SACExpertConfig,
    SACStateController,
    build_sac_actor,
    expert_folder,
    load_sac_expert,
    save_sac_expert,
    state_observation,
    train_command,
)

CUP = "dmc/ball_in_cup-catch"
TINY = SACExpertConfig(env_steps=400, random_frames=200, frames_per_batch=100, batch_size=32, hidden=(32, 32))


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _tiny_flags(tmp_path) -> list[str]:
    return ["--task", CUP, "--sac.env_steps", "400", "--sac.random_frames", "200", "--sac.frames_per_batch", "100",
            "--sac.batch_size", "32", "--sac.hidden", "32", "32", "--eval_every", "200", "--eval_episodes", "1",
            "--final_episodes", "1", "--cache_dir", str(tmp_path), "--progress_bar", "False"]


def _saved_untrained(tmp_path, cfg: SACExpertConfig = TINY):
    actor = build_sac_actor(8, 2, cfg.hidden)
    return save_sac_expert(CUP, cfg, actor, ["position", "velocity"], 8, 2, {"note": "untrained"}, tmp_path)


@pytest.mark.slow  # ~15 s of CPU (400 env steps, 200 SAC updates, 3 short episodes); 90 s wall on the loaded cores
def test_a_short_sac_run_writes_an_expert_that_loads_and_drives_the_rl4d_sim(tmp_path):
    from envs.dmc_env import DMCSim
    from envs.tasks import get_task
    from recipes.train_state_expert import main

    report = main(_tiny_flags(tmp_path))
    assert report["env_steps"] == 400 and report["gradient_steps"] == 200  # updates start after the random frames
    assert [e["env_steps"] for e in report["evals"]] == [200, 400]
    assert report["final_episodes"] == 1 and 0.0 <= report["final_success_rate"] <= 100.0
    expert = load_sac_expert(CUP, TINY, tmp_path)
    assert expert.path == expert_folder(CUP, TINY, tmp_path) and expert.metadata["report"] == report
    assert expert.obs_keys == ["position", "velocity"]

    sim = DMCSim(get_task(CUP))
    try:
        sim.reset(3)
        controller = SACStateController(expert)
        controller.reset(sim, 0)
        first = controller.act(sim)
        assert first.shape == (2,) and first.dtype == np.float32 and np.all(np.abs(first) <= 1)
        np.testing.assert_array_equal(controller.act(sim), first)  # deterministic: tanh(loc)
        loc = expert.actor.module[0].module(torch.from_numpy(state_observation(sim.physics, sim.dm_env.task,
                                                                        expert.obs_keys)))[0]
        np.testing.assert_allclose(first, torch.tanh(loc).detach().numpy(), atol=1e-6)
    finally:
        sim.close()
    # the same config again: the cached expert is reused, not retrained
    assert main(_tiny_flags(tmp_path)) == report


@pytest.mark.slow  # ~3 s of CPU (100 SAC updates), a minute of wall time on the loaded cores
def test_a_stopped_run_is_cached_under_the_steps_it_trained(tmp_path):
    """``--time_limit_s`` (like Ctrl-C / SIGTERM) ends training after the current batch; the folder is the one of
    ``--sac.env_steps <steps done>``, never the longer config's."""
    import dataclasses

    from recipes.train_state_expert import main

    flags = _tiny_flags(tmp_path) + ["--sac.random_frames", "0", "--time_limit_s", "1e-6", "--eval_every", "0",
                                     "--final_episodes", "0"]
    report = main(flags)
    assert report["env_steps"] == 100 and report["gradient_steps"] == 100
    trained = dataclasses.replace(TINY, random_frames=0, env_steps=100)
    assert load_sac_expert(CUP, trained, tmp_path).metadata["report"] == report
    assert not expert_folder(CUP, dataclasses.replace(TINY, random_frames=0), tmp_path).exists()

    from agents.training.user_errors import ConfigError

    untrained = tmp_path / "untrained"  # stopped while still acting at random: an error, nothing cached
    with pytest.raises(ConfigError, match="before any gradient step"):
        main(_tiny_flags(untrained) + ["--time_limit_s", "1e-6", "--eval_every", "0", "--final_episodes", "0"])
    assert not any(p.is_file() for p in untrained.rglob("*"))


def test_stop_requests_turn_the_first_signal_into_a_flag_and_the_second_into_an_interrupt():
    import os
    import signal

    from recipes.train_state_expert import stop_requests

    before = signal.getsignal(signal.SIGTERM)
    with stop_requests() as requests:
        os.kill(os.getpid(), signal.SIGTERM)
        assert requests == {"signal": "SIGTERM"}
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("task", [CUP, "dmc/finger-turn_easy"])
def test_the_observation_rebuilt_from_physics_equals_dmcontrolenv(task):
    """rl4d's DMCSim and the trainer's DMControlEnv started from the same seed and given the same actions: the
    controller's observation equals the trainer's ``observation`` bit for bit, after the reset and each step."""
    from envs.dmc_env import DMCSim
    from envs.tasks import get_task
    from recipes.train_state_expert import make_sac_env

    env, keys = make_sac_env(task, seed=0)
    sim = DMCSim(get_task(task))
    try:
        seed = 7
        sim.reset(seed)
        env.base_env._env.task._random = np.random.RandomState(seed)  # what DMCSim.reset does
        td = env.reset()
        rng = np.random.default_rng(0)
        for step in range(4):
            rebuilt = state_observation(sim.physics, sim.dm_env.task, keys)
            assert rebuilt.dtype == np.float32
            np.testing.assert_array_equal(rebuilt, td["observation"].numpy(), err_msg=f"step {step}")
            action = rng.uniform(-1, 1, size=2).astype(np.float32)
            sim.step(action)
            td = env.step(td.set("action", torch.from_numpy(action)))["next"]
        assert np.abs(rebuilt).sum() > 0
    finally:
        sim.close()
        env.close()


def test_a_garbled_or_mismatching_cache_is_one_clear_error_and_never_retrained(tmp_path, capsys):
    from agents.training.user_errors import run_cli
    from recipes.train_state_expert import main

    folder = _saved_untrained(tmp_path)
    load_sac_expert(CUP, TINY, tmp_path)  # intact: loads
    actor_file = folder / ACTOR_FILE
    blob = actor_file.read_bytes()
    actor_file.write_bytes(blob[:-10] + b"0123456789")
    with pytest.raises(DamagedCacheError, match="do not match the SHA-256"):
        load_sac_expert(CUP, TINY, tmp_path)
    # the recipe with the same config does not train over it: one error line, exit status 2, file untouched
    with pytest.raises(SystemExit) as stop:
        run_cli(main, _tiny_flags(tmp_path))
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: ") and "--rebuild True" in err
    assert actor_file.read_bytes()[-10:] == b"0123456789"

    actor_file.write_bytes(blob)
    meta_file = folder / "metadata.json"
    meta = json.loads(meta_file.read_text())
    meta["config"]["lr"] = 1.0  # edited: no longer the config the folder is named after
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(DamagedCacheError, match="config differs"):
        load_sac_expert(CUP, TINY, tmp_path)
    meta_file.write_text("{not json")
    with pytest.raises(DamagedCacheError, match="unreadable"):
        load_sac_expert(CUP, TINY, tmp_path)


def test_make_expert_names_the_exact_training_command_then_loads_the_cached_expert(tmp_path, monkeypatch):
    from envs import make_env
    from envs.experts import make_expert

    monkeypatch.setenv("RL4D_CACHE", str(tmp_path))
    env = make_env(CUP, observations=("agent_pos",), seed=0)
    try:
        with pytest.raises(MissingCacheFileError) as err:
            make_expert(CUP, env)
        assert "python recipes/train_state_expert.py --task dmc/ball_in_cup-catch" in str(err.value)
        assert str(expert_folder(CUP, EXPERT_CONFIGS[CUP])) in str(err.value)
        assert train_command(CUP) == "python recipes/train_state_expert.py --task dmc/ball_in_cup-catch"

        _saved_untrained(None, EXPERT_CONFIGS[CUP])  # the registered config's folder under $RL4D_CACHE/experts
        policy = make_expert(CUP, env)
        td = policy(env.reset())
        sim = policy.sim
        expected = policy.controller.expert.actor.module[0].module(torch.from_numpy(
            state_observation(sim.physics, sim.dm_env.task, ["position", "velocity"])))[0]
        np.testing.assert_allclose(td["action"].numpy(), torch.tanh(expected).detach().numpy(), atol=1e-6)
    finally:
        env.close()


def test_unknown_or_non_dmc_tasks_are_clear_errors(tmp_path):
    from agents.training.user_errors import ConfigError
    from envs.tasks import UnknownTaskError
    from recipes.train_state_expert import main

    with pytest.raises(UnknownTaskError, match="Registered"):
        main(["--task", "dmc/ball_in_cup-throw", "--cache_dir", str(tmp_path)])
    with pytest.raises(ConfigError, match="dm_control tasks"):
        main(["--task", "adroit/door", "--cache_dir", str(tmp_path)])
    assert not any(tmp_path.iterdir())  # nothing trained, nothing written


def test_config_validation_and_fingerprint():
    with pytest.raises(ValueError, match="multiple"):
        SACExpertConfig(random_frames=150, frames_per_batch=100)
    with pytest.raises(ValueError, match="below"):
        SACExpertConfig(env_steps=200, random_frames=200, frames_per_batch=100)
    assert TINY.fingerprint(CUP) == SACExpertConfig(**vars(TINY)).fingerprint(CUP)
    assert TINY.fingerprint(CUP) != SACExpertConfig(**{**vars(TINY), "seed": 1}).fingerprint(CUP)
    assert TINY.fingerprint(CUP) != TINY.fingerprint("dmc/finger-turn_easy")


def test_demo_cache_key_follows_the_learned_expert_config():
    from envs.demos import expert_version

    assert expert_version(CUP) == f"dmc-sac-1-{EXPERT_CONFIGS[CUP].fingerprint(CUP)}"
    assert expert_version("dmc/finger-turn_easy").startswith("dmc-sac-1-")
