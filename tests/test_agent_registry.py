"""The agent registry (agents/registry.py), restoring runs from it, and the generic recipes' suite presets."""

import json
import sys

import pytest
import torch
from torch import nn

from agents.registry import agent_names, get_agent

torch.set_num_threads(1)


def test_every_agent_module_declares_its_registry_entry():
    assert agent_names() == ["diffuview", "dp", "dp3", "dp4"]
    for name in agent_names():
        spec = get_agent(name)
        assert spec.name == name and spec.config_class().agent == name
        assert "agent_pos" in spec.data_keys
    assert get_agent("dp4").data_keys[:2] == ("agent_pos", "point_cloud")
    assert get_agent("diffuview").restore_builder() is not get_agent("diffuview").build
    with pytest.raises(KeyError, match="registered agents"):
        get_agent("dp5")


def _tiny_model(agent):
    if agent == "dp3":
        from agents.dp3 import DP3Config

        return DP3Config.quick(down_dims=(16, 32), pc_out_dim=16, state_hidden_dims=(16,), n_groups=4)
    from agents.dp4 import DP4Config

    return DP4Config.quick(down_dims=(16, 32), pc_out_dim=16, state_hidden_dims=(16,), n_groups=4,
                           voxel_resolution=6, voxel_width=4, voxel_feature_dim=8, voxel_out_dim=16,
                           regressor_hidden_dim=16, regressor_layers=1, deformation_hidden_dim=16,
                           deformation_layers=1)


@pytest.mark.parametrize("agent, task, state_dim, old_class", [
    ("dp3", "metaworld/reach-v3", 4, "__main__.DP3MetaWorldConfig"),        # `python recipes/dp3_metaworld.py`
    ("dp4", "adroit/hammer", 26, "recipes.dp4_adroit.DP4AdroitConfig"),     # imported from Python
])
def test_a_run_dir_written_the_old_way_restores_without_importing_recipes(agent, task, state_dim, old_class,
                                                                          tmp_path, monkeypatch):
    """config.json as the per-suite recipes wrote it (their config class, now gone, named in ``_config_class``):
    the ``agent`` field alone rebuilds the policy, with the checkpoint's weights, and no recipe is imported."""
    from agents.imitation import DataConfig
    from agents.restore import restore_policy
    from agents.training.checkpoint import CheckpointManager
    from agents.training.config import config_to_dict, save_config

    spec = get_agent(agent)
    cfg = spec.config_class(task=task, run_dir=str(tmp_path), model=_tiny_model(agent),
                            data=DataConfig(num_demos=2, image_size=(32, 32), num_points=64))
    parts = spec.build(cfg.model, {"agent_pos": (state_dim,), "point_cloud": (64, 6)}, 4 if agent == "dp3" else 26,
                       task=task)
    with torch.no_grad():
        for p in parts.policy.parameters():
            p.add_(torch.randn_like(p))  # weights unlike a fresh build's
    save_config(cfg, tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["_config_class"] = old_class
    (tmp_path / "config.json").write_text(json.dumps(config, indent=2))
    CheckpointManager(tmp_path / "checkpoints", agent=agent, config=cfg).save(
        3, nn.ModuleDict({"model": parts.policy}), {}, ema_model=parts.policy)

    for name in [m for m in sys.modules if m == "recipes" or m.startswith("recipes.")] + ["recipes"]:
        monkeypatch.setitem(sys.modules, name, None)  # any recipe import now fails
    policy, restored_cfg, env_factory = restore_policy(tmp_path)
    assert type(restored_cfg) is spec.config_class and config_to_dict(restored_cfg) == config_to_dict(cfg)
    saved = parts.policy.state_dict()
    for key, value in policy.state_dict().items():
        torch.testing.assert_close(value, saved[key], rtol=0, atol=0, msg=key)
    assert env_factory.args == (task,) and env_factory.keywords["num_points"] == 64


def test_restore_refuses_an_unknown_agent(tmp_path):
    from agents.restore import restore_policy

    (tmp_path / "config.json").write_text(json.dumps({"agent": "dp5", "task": "adroit/door"}))
    with pytest.raises(KeyError, match="unknown agent 'dp5'"):
        restore_policy(tmp_path)


def _resolved(recipe, argv, monkeypatch):
    """The config a recipe would run with (run_imitation stubbed out)."""
    import importlib

    monkeypatch.setattr("agents.imitation.run_imitation", lambda cfg, *args, **kwargs: cfg)
    return importlib.import_module(f"recipes.{recipe}").main(argv)


def test_generic_recipe_takes_the_suite_presets_of_its_task(monkeypatch):
    from agents.training.config import config_to_dict

    mw = _resolved("dp3", ["--task", "metaworld/reach-v3"], monkeypatch)
    named = _resolved("dp3_metaworld", ["--task", "reach-v3"], monkeypatch)
    assert config_to_dict(mw) == config_to_dict(named)  # the named recipe is the generic one, suite pinned
    ms = _resolved("dp3", ["--task=maniskill/PickCube-v1", "--preset", "paper"], monkeypatch)
    assert ms.task == "maniskill/PickCube-v1" and ms.data.stop_after_success and ms.train.batch_size == 128
    adroit = _resolved("dp4", [], monkeypatch)  # no --task: adroit/hammer, the main job's presets
    assert adroit.task == "adroit/hammer" and not adroit.data.stop_after_success
    assert adroit.model.clock_key == "episode_progress" and adroit.data.action_noise == 0.05
    dp = _resolved("dp_metaworld", ["--task", "adroit/hammer"], monkeypatch)  # MetaWorld presets on any task
    assert dp.task == "adroit/hammer" and dp.data.stop_after_success and dp.train.steps == 600


def test_door_gets_its_own_quick_budget_and_flags_still_win(monkeypatch):
    from agents.recipe_runner import presets_for_task

    dp4 = _resolved("dp4_adroit", ["--task", "door"], monkeypatch)
    assert (dp4.task, dp4.train.steps, dp4.train.eval_every) == ("adroit/door", 6000, 0)
    dp3 = _resolved("dp3", ["--task", "adroit/door"], monkeypatch)
    assert (dp3.train.steps, dp3.train.eval_every) == (6000, 3000)
    assert _resolved("dp4_adroit", ["--task", "door", "--train.steps", "500"], monkeypatch).train.steps == 500
    assert _resolved("dp3_adroit", ["--task", "hammer"], monkeypatch).train.steps == 2000
    assert _resolved("dp4_adroit", ["--task", "door", "--preset", "paper"], monkeypatch).train.steps == 100_000
    assert _resolved("dp3_metaworld", ["--task", "adroit/door"], monkeypatch).train.steps == 1500  # pinned presets
    with pytest.raises(ValueError, match="presets that do not exist"):
        presets_for_task({"quick": dict}, "adroit/door", {"adroit/door": {"fast": lambda cfg: cfg}})


def test_every_generic_recipe_has_presets_for_every_suite(monkeypatch):
    import importlib

    from envs.suite_defaults import SUITE_DEFAULTS

    for recipe in ("dp", "dp3", "dp4", "diffuview"):
        assert set(importlib.import_module(f"recipes.{recipe}").PRESETS) == set(SUITE_DEFAULTS), recipe
    dmc = _resolved("dp3", ["--task", "dmc/reacher-easy"], monkeypatch)
    assert dmc.task == "dmc/reacher-easy" and dmc.data.stop_after_success


def test_generic_recipe_refuses_a_suite_it_has_no_presets_for(monkeypatch):
    from agents.training.user_errors import ConfigError

    with pytest.raises(ConfigError, match="no presets for the 'robosuite' suite"):
        _resolved("dp3", ["--task", "robosuite/Lift"], monkeypatch)
