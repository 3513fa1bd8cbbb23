"""Per-task demo defaults a recipe fills in: the expert's recommended DART noise."""

import dataclasses

from agents.imitation import DataConfig, ImitationConfig, resolve_run
from envs.demos import default_action_noise


def test_default_action_noise_per_task_and_explicit_values_win():
    assert default_action_noise("adroit/hammer") == 0.05 and default_action_noise("adroit/door") == 0.05
    assert default_action_noise("adroit/pen") == 0.0  # noise breaks the pen's rehearsal playback
    assert default_action_noise("metaworld/reach-v3") == 0.0
    cfg = ImitationConfig(task="hammer", data=DataConfig())
    assert cfg.data.action_noise is None
    assert resolve_run(cfg, suite="adroit").data.action_noise == 0.05  # the saved config holds the number
    explicit = dataclasses.replace(cfg, data=DataConfig(action_noise=0.0))
    assert resolve_run(explicit, suite="adroit").data.action_noise == 0.0
