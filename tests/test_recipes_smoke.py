"""End-to-end smoke runs of the DP3 and DP recipes: real expert demos, a few real training steps, one evaluation
episode through a Collector, and the results files a user reads."""

import json

import pytest
from _tiny_runs import tiny_recipe_args


@pytest.mark.slow
@pytest.mark.parametrize("recipe", ["dp3_metaworld", "dp_metaworld"])
def test_recipe_trains_evaluates_and_writes_results(recipe, tmp_path, rl4d_cache, request):
    if recipe == "dp3_metaworld":  # the session's shared tiny DP3 run is exactly this command
        run_dir, summary = request.getfixturevalue("tiny_dp3_run")
    else:
        module = __import__(f"recipes.{recipe}", fromlist=["main"])
        run_dir = tmp_path / "run"
        summary = module.main(tiny_recipe_args(run_dir))

    group = summary["groups"][0]
    assert group["task"] == "metaworld/reach-v3"
    assert 0.0 <= group["final_mean"] <= 1.0
    evals = [json.loads(line) for line in (run_dir / "evals.jsonl").read_text().splitlines()]
    assert evals[-1]["step"] == 4 and evals[-1]["episodes"] == 1
    assert (run_dir / "results.md").read_text().startswith("| agent")
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir())  # checkpoints written
    config = json.loads((run_dir / "config.json").read_text())
    assert config["data"]["num_demos"] == 2 and config["train"]["steps"] == 4


@pytest.mark.slow
def test_dp3_resume_continues_a_finished_run_without_retraining(tmp_path, rl4d_cache):
    from recipes import dp3_adroit

    run_dir = tmp_path / "run"
    args = tiny_recipe_args(run_dir, "relocate")
    first = dp3_adroit.main(args)
    again = dp3_adroit.main(args + ["--resume"])
    assert again["runs"][0]["final_step"] == first["runs"][0]["final_step"] == 4


def test_unknown_config_key_is_a_clear_error(capsys):
    from recipes import dp3_metaworld

    with pytest.raises(SystemExit):
        dp3_metaworld.main(["--train.learning_rate", "1e-3"])
    assert "learning_rate" in capsys.readouterr().err


def test_data_max_attempts_reaches_demo_collection(tmp_path, monkeypatch):
    """``--data.max_attempts`` (named by collect_demos' "Raise max_attempts" error) is passed on to it, and checked."""
    import envs.demos
    from agents.imitation import DataConfig
    from recipes import dp3_metaworld

    seen = {}

    def fake_collect(*args, **kwargs):
        seen.update(kwargs)
        raise KeyboardInterrupt  # stop the recipe right here: only the wiring is under test

    monkeypatch.setattr(envs.demos, "collect_demos", fake_collect)
    with pytest.raises(KeyboardInterrupt):
        dp3_metaworld.main(tiny_recipe_args(tmp_path / "run") + ["--data.max_attempts", "7"])
    assert seen["max_attempts"] == 7
    with pytest.raises(ValueError, match="max_attempts"):
        DataConfig(num_demos=5, max_attempts=3)
