"""Config validation, tyro CLI overrides, presets and (de)serialisation."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from agents.training.config import (
    EvalConfig,
    ExperimentConfig,
    TrainConfig,
    WandbConfig,
    config_fingerprint,
    load_config,
    parse_config,
    save_config,
)

torch.set_num_threads(1)


def debug_preset() -> ExperimentConfig:
    return ExperimentConfig(agent="dp3", train=TrainConfig(steps=10, warmup_steps=2, lr=3e-4),
                            eval=EvalConfig(episodes=4, n_envs=2))


PRESETS = {"debug": debug_preset, "default": ExperimentConfig}


def test_defaults_validate_and_wandb_is_offline():
    cfg = ExperimentConfig()
    assert cfg.wandb.mode == "offline"
    assert cfg.train.steps == 3000 and cfg.train.epochs is None


def test_cli_overrides_dotted_flags():
    cfg = parse_config(ExperimentConfig, PRESETS, ["--train.lr", "1e-3", "--wandb.mode", "online",
                                                   "--train.weight-decay", "0.01", "--train.betas", "0.9", "0.99",
                                                   "--train.ema", "False", "--wandb.tags", "a", "b"])
    assert cfg.train.lr == 1e-3 and cfg.wandb.mode == "online" and cfg.train.weight_decay == 0.01
    assert cfg.train.betas == (0.9, 0.99) and cfg.train.ema is False and cfg.wandb.tags == ("a", "b")


def test_equals_form_and_none_values():
    cfg = parse_config(ExperimentConfig, PRESETS, ["--train.grad_clip=None", "--train.seed=3"])
    assert cfg.train.grad_clip is None and cfg.train.seed == 3


def test_preset_selects_defaults_and_flags_override_it():
    cfg = parse_config(ExperimentConfig, PRESETS, ["--preset", "debug", "--train.lr", "1e-5"])
    assert cfg.agent == "dp3" and cfg.train.steps == 10 and cfg.eval.n_envs == 2
    assert cfg.train.lr == 1e-5  # flag wins over the preset
    cfg2 = parse_config(ExperimentConfig, PRESETS, ["--train.lr", "1e-5", "--preset=debug"])  # order-free
    assert cfg2 == cfg


def test_unknown_preset_lists_valid_ones():
    with pytest.raises(ValueError, match=r"unknown preset 'nope'.*debug"):
        parse_config(ExperimentConfig, PRESETS, ["--preset", "nope"])


def test_unknown_flag_is_a_clear_error(capsys):
    with pytest.raises(SystemExit) as e:
        parse_config(ExperimentConfig, PRESETS, ["--train.lrr", "1e-3"])
    assert e.value.code != 0
    err = capsys.readouterr()
    text = err.err + err.out
    assert "--train.lrr" in text and "Unrecognized" in text


def test_bad_value_is_a_clear_error(capsys):
    with pytest.raises(SystemExit):
        parse_config(ExperimentConfig, PRESETS, ["--wandb.mode", "sometimes"])
    err = capsys.readouterr()
    assert "sometimes" in err.err + err.out
    with pytest.raises(SystemExit):
        parse_config(ExperimentConfig, PRESETS, ["--train.lr", "-1"])
    err = capsys.readouterr()
    assert "train.lr must be > 0" in err.err + err.out


@pytest.mark.parametrize("kwargs, match", [
    (dict(steps=None, epochs=None), "exactly one of train.steps or train.epochs"),
    (dict(steps=100, epochs=3), "exactly one of train.steps or train.epochs"),
    (dict(steps=10, warmup_steps=20), "warmup_steps .* cannot exceed"),
    (dict(device="cpu", amp="bf16"), "needs CUDA"),
    (dict(ema_min_decay=0.5, ema_max_decay=0.4), "ema_min_decay"),
    (dict(grad_clip=0.0), "grad_clip"),
    (dict(num_threads=0), "num_threads must be >= 1 or None"),
])
def test_impossible_train_combinations(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kwargs)


def test_impossible_eval_and_cross_field_combinations():
    with pytest.raises(ValueError, match="n_envs .* cannot exceed"):
        EvalConfig(episodes=2, n_envs=4)
    with pytest.raises(ValueError, match="multiple of eval.n_envs"):
        EvalConfig(episodes=5, n_envs=2)
    with pytest.raises(ValueError, match="eval_every .* exceeds train.steps"):
        ExperimentConfig(train=TrainConfig(steps=10, warmup_steps=0, eval_every=50))


def test_save_load_round_trip_json_and_yaml(tmp_path):
    cfg = debug_preset()
    save_config(cfg, tmp_path)
    data = json.loads((tmp_path / "config.json").read_text())
    assert data["_fingerprint"] == config_fingerprint(cfg)
    assert load_config(ExperimentConfig, tmp_path) == cfg
    assert load_config(ExperimentConfig, tmp_path / "config.yaml") == cfg


def test_load_config_rejects_unknown_keys(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"agent": "x", "trian": {}}))
    with pytest.raises(KeyError, match="trian"):
        load_config(ExperimentConfig, tmp_path)


def test_fingerprint_ignores_runtime_fields_only():
    base = ExperimentConfig()
    runtime = dataclasses.replace(base, run_dir="elsewhere", wandb=WandbConfig(mode="disabled"),
                                  train=dataclasses.replace(base.train, log_every=7, resume=True, device="cpu",
                                                            num_threads=None),
                                  eval=EvalConfig(episodes=2))
    assert config_fingerprint(runtime) == config_fingerprint(base)
    changed = dataclasses.replace(base, train=dataclasses.replace(base.train, lr=5e-4))
    assert config_fingerprint(changed) != config_fingerprint(base)


def test_num_threads_flag_default_and_none():
    assert parse_config(ExperimentConfig, PRESETS, []).train.num_threads == 1
    assert parse_config(ExperimentConfig, PRESETS, ["--train.num_threads", "None"]).train.num_threads is None
    assert parse_config(ExperimentConfig, PRESETS, ["--train.num_threads", "2"]).train.num_threads == 2


def test_bare_resume_flag_is_shorthand():
    assert parse_config(ExperimentConfig, PRESETS, ["--resume"]).train.resume is True
    assert parse_config(ExperimentConfig, PRESETS, []).train.resume is False
