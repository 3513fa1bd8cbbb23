"""A run dir records the demos it trained on (demos.json); a restore or resume uses those, or refuses one line."""
from __future__ import annotations

import json
import shutil

import pytest

from agents.run_demos import DEMO_RECORD, DemosChanged, run_demos

pytestmark = pytest.mark.slow  # restores the session's tiny DP3 run (a training, once per session)


def _copy(tiny_dp3_run, tmp_path):
    run_dir, _ = tiny_dp3_run
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    return copy


def test_the_run_records_its_demos_and_a_restore_serves_that_folder(tiny_dp3_run, tmp_path, rl4d_cache):
    from agents.restore import restore_training

    run = _copy(tiny_dp3_run, tmp_path)
    record = json.loads((run / DEMO_RECORD).read_text())
    assert record["num_rows"] > 0 and "action" in record["column_checksums"]
    assert record["config"]["task"] == "metaworld/reach-v3"
    restored = restore_training(run)  # the recorded folder (the session fixture's own cache), not a new collection
    assert str(restored.demos.path.resolve()) == record["path"] and not rl4d_cache.exists()


def test_a_gone_folder_is_collected_again_and_must_match(tiny_dp3_run, tmp_path, rl4d_cache):
    from agents.dp3 import DP3RunConfig
    from agents.training.config import load_config

    run = _copy(tiny_dp3_run, tmp_path)
    cfg = load_config(DP3RunConfig, run)
    keys = ("point_cloud", "agent_pos")
    record = json.loads((run / DEMO_RECORD).read_text())
    record["path"] = str(tmp_path / "gone")  # the cache folder was deleted: the same config collects it again
    (run / DEMO_RECORD).write_text(json.dumps(record))
    demos = run_demos(run, cfg, keys)
    assert demos.path.is_relative_to(rl4d_cache)
    record["column_checksums"]["action"] = "not-these-actions"  # ... but the expert now records other episodes
    (run / DEMO_RECORD).write_text(json.dumps(record))
    shutil.rmtree(demos.path)
    with pytest.raises(DemosChanged, match=r"column 'action'.*start a new run"):
        run_demos(run, cfg, keys)
    (run / DEMO_RECORD).write_text("{torn")
    with pytest.raises(DemosChanged, match="not valid JSON"):
        run_demos(run, cfg, keys)
    assert run_demos(run, cfg, keys, use_record=False).path.is_dir()  # a new run ignores the record
