"""The diffusion-config base (agents/diffusion_config.py), the one timeline check (envs/timeline.py), and pinned
config fingerprints: a saved run resumes only while its config's fingerprint is unchanged."""

import dataclasses

import pytest

from agents.diffusion_config import BETA_SCHEDULES, PREDICTION_TYPES, DiffusionConfig
from agents.diffuview import DiffuViewConfig, DiffuViewRunConfig
from agents.dp import DPConfig, DPRunConfig
from agents.dp3 import DP3Config, DP3RunConfig
from agents.dp4 import DP4Config, DP4RunConfig
from agents.training.config import config_fingerprint, parse_config
from agents.unet_diffusion import UNetDiffusionConfig
from envs.timeline import check_timeline

MODEL_CONFIGS = (DPConfig, DP3Config, DP4Config, DiffuViewConfig)
DIFFUSION_FIELDS = ("horizon", "n_obs_steps", "n_action_steps", "num_train_timesteps", "num_inference_steps",
                    "prediction_type", "beta_schedule", "clip_sample")


def test_every_agent_config_inherits_the_diffusion_fields_once():
    assert [f.name for f in dataclasses.fields(DiffusionConfig)] == list(DIFFUSION_FIELDS)
    for cls in MODEL_CONFIGS:
        assert issubclass(cls, DiffusionConfig)
        names = [f.name for f in dataclasses.fields(cls)]
        assert names[:len(DIFFUSION_FIELDS)] == list(DIFFUSION_FIELDS) and len(set(names)) == len(names)
    assert issubclass(DPConfig, UNetDiffusionConfig) and issubclass(DP3Config, UNetDiffusionConfig)
    # each agent keeps its own defaults
    assert (DPConfig().horizon, DPConfig().n_action_steps, DPConfig().prediction_type) == (16, 8, "epsilon")
    assert (DP3Config().horizon, DP3Config().n_action_steps, DP3Config().prediction_type) == (4, 3, "sample")
    assert (DiffuViewConfig().horizon, DiffuViewConfig().n_action_steps) == (10, 8)


@pytest.mark.parametrize("cls", MODEL_CONFIGS)
def test_bad_diffusion_settings_are_refused_by_every_config(cls):
    with pytest.raises(ValueError, match="n_obs_steps - 1 \\+ n_action_steps <= horizon"):
        cls(n_obs_steps=2, n_action_steps=16, horizon=16)
    with pytest.raises(ValueError, match="prediction_type"):
        cls(prediction_type="v_prediction")
    with pytest.raises(ValueError, match="beta_schedule"):
        cls(beta_schedule="cosine")
    with pytest.raises(ValueError, match="num_inference_steps"):
        cls(num_inference_steps=200)
    assert PREDICTION_TYPES == ("epsilon", "sample") and "squaredcos_cap_v2" in BETA_SCHEDULES


def test_the_timeline_check_is_the_one_the_sampler_and_policy_use():
    check_timeline(horizon=4, n_obs_steps=2, n_action_steps=3)  # DP3: a_t..a_t+2 end the chunk
    for bad in ((4, 2, 4), (4, 0, 1), (4, 2, 0), (2, 4, 1)):
        with pytest.raises(ValueError, match="Tp="):
            check_timeline(*bad)
    from agents import diffusion_policy
    from envs import window_sampler

    assert window_sampler.check_timeline is check_timeline
    assert diffusion_policy.check_diffusion_settings.__module__ == "agents.diffusion_config"


def test_the_flags_stay_flat():
    cfg = parse_config(DP3RunConfig, argv=["--model.horizon", "8", "--model.prediction_type", "epsilon",
                                           "--model.down_dims", "16", "32"])
    assert (cfg.model.horizon, cfg.model.prediction_type, cfg.model.down_dims) == (8, "epsilon", (16, 32))
    with pytest.raises(SystemExit):  # a Literal: tyro refuses other values
        parse_config(DP3RunConfig, argv=["--model.prediction_type", "v"])


# The fingerprints of the default run configs and of every recipe preset, as saved in the checkpoints of runs
# made with them. A change here means those runs no longer resume (and their results no longer match a rerun):
# update a pin only for a deliberate change of what a run computes.
PINNED = {
    "dp": "86086f580247dc9f", "dp3": "ff92d79b66e9c029", "dp4": "aab9888af94512f8", "diffuview": "e036f2428237d082",
    "diffuview.adroit.paper": "714dccb144ce96e9", "diffuview.adroit.quick": "fd697ac8af3bbe71",
    "diffuview.dmc.paper": "1fbba42faed19a0d", "diffuview.dmc.quick": "77d318c8e496ff38",
    "diffuview.maniskill.paper": "c1f415e5a31931ff", "diffuview.maniskill.quick": "d94d0c44ba998240",
    "diffuview.metaworld.paper": "936d010ea0ef2f0c", "diffuview.metaworld.quick": "ba2eaa3d0cc6a754",
    "dp.adroit.paper": "df5a98edcbe3c734", "dp.adroit.quick": "f7a30e93eb9102d5",
    "dp.dmc.paper": "1d99b3bdcc4dc7fd", "dp.dmc.quick": "fcbe5184812a8a57",
    "dp.maniskill.paper": "0ad8156a7ab809fd", "dp.maniskill.quick": "4793042131e2fba9",
    "dp.metaworld.paper": "e25d741c5828864c", "dp.metaworld.quick": "88649e647f6c0d05",
    "dp3.adroit.paper": "7d119d0a3d79f6a0", "dp3.adroit.quick": "2665e7737e5dad9d",
    "dp3.dmc.paper": "41ef35cf3fb373d7", "dp3.dmc.quick": "dae9c514c44557c5",
    "dp3.maniskill.paper": "a31658360733996d", "dp3.maniskill.quick": "d0e8e590ec70ade4",
    "dp3.metaworld.paper": "34ee26243b8dd334", "dp3.metaworld.quick": "5eeaddbb313fa235",
    "dp4.adroit.paper": "2cf672c6956d6e76", "dp4.adroit.quick": "e44ef8a3930d904c",
    "dp4.dmc.paper": "904fea2b76c68d2e", "dp4.dmc.quick": "f722dad678afb6ae",
    "dp4.maniskill.paper": "aac5547903497b07", "dp4.maniskill.quick": "7ea769ee15be4b6a",
    "dp4.metaworld.paper": "ac1033a34fbac152", "dp4.metaworld.quick": "67008c43e480ff95",
}


def _fingerprints() -> dict[str, str]:
    import importlib

    out = {cls().agent: config_fingerprint(cls()) for cls in (DPRunConfig, DP3RunConfig, DP4RunConfig,
                                                              DiffuViewRunConfig)}
    for agent in ("dp", "dp3", "dp4", "diffuview"):
        for suite, presets in importlib.import_module(f"recipes.{agent}").PRESETS.items():
            out.update({f"{agent}.{suite}.{name}": config_fingerprint(make()) for name, make in presets.items()})
    return out


def test_config_fingerprints_of_the_defaults_and_presets_are_pinned():
    got = _fingerprints()
    changed = {k: (PINNED.get(k), v) for k, v in got.items() if PINNED.get(k) != v}
    assert not changed, f"fingerprints changed (pinned, now): {changed}"
    assert set(got) == set(PINNED)
