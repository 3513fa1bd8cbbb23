"""View-shift evaluation: rebuilding policies from run dirs (``agents.restore``), the success table and plot, and an
end-to-end run of ``recipes/viewshift_eval.py`` on tiny trained runs (slow)."""

import json

import pytest
import torch
from _tiny_runs import tiny_recipe_args

torch.set_num_threads(1)


def test_restore_needs_a_run_dir(tmp_path):
    from agents.restore import restore_policy

    with pytest.raises(FileNotFoundError, match="config.json"):
        restore_policy(tmp_path)


def test_table_groups_seeds_and_plot_is_written(tmp_path):
    from recipes.viewshift_eval import ViewShiftConfig, group_runs, markdown, plot

    angles = (0.0, 30.0)
    records = [
        {"run_dir": "a0", "agent": "dp3", "task": "metaworld/reach-v3", "seed": 0, "success": {"0": 1.0, "30": 0.5}},
        {"run_dir": "a1", "agent": "dp3", "task": "metaworld/reach-v3", "seed": 1, "success": {"0": 0.5, "30": 0.0}},
        {"run_dir": "b0", "agent": "diffuview", "task": "metaworld/reach-v3", "seed": 0,
         "success": {"0": 1.0, "30": 1.0}},
    ]
    groups = group_runs(records, angles)
    dp3 = next(g for g in groups if g["agent"] == "dp3")
    assert dp3["seeds"] == 2 and dp3["mean"] == {"0": 0.75, "30": 0.25}
    assert dp3["std"]["0"] == pytest.approx(0.3535, abs=1e-3) and dp3["average"] == 0.5
    table = markdown(records, groups, angles, episodes=2)
    assert "| dp3 | metaworld/reach-v3 | 2 | 0.75 ± 0.35 | 0.25 ± 0.35 | 0.50 |" in table
    path = plot(groups, angles, tmp_path / "vs.png")
    assert path.stat().st_size > 1000
    with pytest.raises(ValueError, match="run dir"):
        ViewShiftConfig()
    with pytest.raises(ValueError, match="multiple"):
        ViewShiftConfig(run_dirs=("x",), episodes=3, n_envs=2)


def test_merge_combines_earlier_evaluations_and_refuses_different_episodes(tmp_path):
    from recipes import viewshift_eval

    def write(name, agent, task, rates, episodes=10):
        d = tmp_path / name
        d.mkdir()
        run = {"run_dir": f"runs/{agent}", "agent": agent, "task": task, "seed": 0,
               "success": {"0": rates[0], "30": rates[1]}}
        (d / "viewshift.json").write_text(json.dumps({"angles": [0.0, 30.0], "episodes": episodes, "seed": 100000,
                                                      "groups": [], "runs": [run]}))
        return str(d)

    a = write("a", "dp3", "metaworld/reach-v3", (1.0, 0.9))
    b = write("b", "diffuview", "metaworld/button-press-v3", (0.2, 0.3))
    result = viewshift_eval.main(["--merge", a, b, "--out_dir", str(tmp_path / "all")])
    assert {(g["agent"], g["task"]) for g in result["groups"]} == {("dp3", "metaworld/reach-v3"),
                                                                 ("diffuview", "metaworld/button-press-v3")}
    assert "| diffuview | metaworld/button-press-v3 | 1 | 0.20 ± 0.00 | 0.30 ± 0.00 | 0.25 |" in \
        (tmp_path / "all" / "viewshift.md").read_text()
    assert (tmp_path / "all" / "viewshift.png").stat().st_size > 1000
    c = write("c", "dp", "metaworld/reach-v3", (0.0, 0.0), episodes=20)
    with pytest.raises(ValueError, match="same episodes"):
        viewshift_eval.main(["--merge", a, c, "--out_dir", str(tmp_path / "bad")])
    with pytest.raises(FileNotFoundError, match="viewshift.json"):
        viewshift_eval.main(["--merge", str(tmp_path / "nowhere"), "--out_dir", str(tmp_path / "bad")])
    with pytest.raises(ValueError, match="one of them"):
        viewshift_eval.ViewShiftConfig(run_dirs=("x",), merge=(a,))
    with pytest.raises(ValueError, match="--angles, --episodes would be ignored"):
        viewshift_eval.ViewShiftConfig(merge=(a,), angles=(0.0, 30.0), episodes=10)
    with pytest.raises(ValueError, match="appears twice"):  # a merged table merged again with its sources
        viewshift_eval.main(["--merge", a, str(tmp_path / "all"), "--out_dir", str(tmp_path / "bad")])


TINY = tiny_recipe_args(None, demos=1, image=24, steps=2, batch=4, eval_steps=6)
DIFFUVIEW_TINY = [
    "--model.text_encoder", "hash", "--model.backbone.image_size", "16", "16", "--model.backbone.latent_resolution",
    "16", "--model.width", "32", "--model.depth", "2", "--model.qformer_dim", "32", "--model.num_queries", "4",
]


@pytest.mark.slow
def test_viewshift_eval_on_a_tiny_diffuview_run(tmp_path, capsys, rl4d_cache):
    from recipes import diffuview_metaworld, viewshift_eval

    run = tmp_path / "diffuview"
    diffuview_metaworld.main(["--run_dir", str(run), *TINY, *DIFFUVIEW_TINY])
    assert "FROM SCRATCH" in capsys.readouterr().out  # no --model.pretrained: said clearly
    out = tmp_path / "vs"
    # the same run twice stands for two runs with one label (an ablation of the same agent, task and seed)
    result = viewshift_eval.main(["--run_dirs", str(run), str(run), "--angles", "0", "30", "--episodes", "1",
                                  "--max_steps", "6", "--out_dir", str(out)])
    saved = json.loads((out / "viewshift.json").read_text())
    assert saved["angles"] == [0.0, 30.0]
    rec = saved["runs"][0]
    assert rec["agent"] == "diffuview" and set(rec["success"]) == {"0", "30"}
    assert all(0.0 <= v <= 1.0 for v in rec["success"].values())
    assert (out / "viewshift.png").stat().st_size > 1000 and "30°" in (out / "viewshift.md").read_text()
    # each angle wrote its own Evaluator record with the shift it ran under
    shifts = sorted(json.loads(p.read_text())["camera_shift_deg"] for p in out.rglob("eval_*.json"))
    assert shifts == [0.0, 0.0, 30.0, 30.0]  # ...in a folder of its own per run: the second did not overwrite
    assert [r["label"] for r in saved["runs"]] == [rec["label"], rec["label"] + "_2"]
    assert result["groups"][0]["seeds"] == 2


@pytest.mark.slow
def test_restore_rebuilds_the_trained_dp3_policy(tmp_path, tiny_dp3_run):
    import shutil

    from agents.restore import restore_policy
    from agents.training.checkpoint import load_weights

    run = tmp_path / "dp3"
    shutil.copytree(tiny_dp3_run[0], run)  # the shared run stays as trained
    config = json.loads((run / "config.json").read_text())
    config["_config_class"] = "__main__.DP3MetaWorldConfig"  # as written by `python recipes/dp3_metaworld.py`
    (run / "config.json").write_text(json.dumps(config))
    policy, cfg, env_factory = restore_policy(run)
    assert cfg.agent == "dp3" and cfg.task == "metaworld/reach-v3"
    assert bool(policy.action_normalizer.fitted)  # normaliser statistics came with the weights
    env = env_factory()
    try:
        td = env.reset()
        assert set(policy.obs_encoder.obs_keys) <= set(td.keys())
    finally:
        env.close()
    # the same weights as the checkpoint's EMA: a second load changes nothing
    obs = {k: td[k].unsqueeze(0).unsqueeze(0).expand(1, policy.n_obs_steps, *td[k].shape)
           for k in policy.obs_encoder.obs_keys}
    a1 = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    load_weights(run, policy, which="ema")
    a2 = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a1, a2)
