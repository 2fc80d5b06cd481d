"""The config groups of TrainConfig (sac / td3 / ik / planner): flags, validation, config.json, --resume, the
device-step cache key and the agent registry. Nothing here compiles a device step."""

import dataclasses
import json
import os

import pytest

from mopa_jax.training import evaluate, programs, run_dir, train
from mopa_jax.agents import AGENTS, TD3
from mopa_jax.agents.td3 import TD3Config
from mopa_jax.config import PlannerConfig, push2d_preset
from mopa_jax.training.train_config import (ALGORITHMS, FIXED_ON_RESUME, FLAG_PATHS, IKSettings, TD3Settings,
                                            build_parser, config_from_json, resolve_config, with_flags)

from tests.training.tiny import TINY

GROUP_FLAGS = ["--td3-target-noise", "0.3", "--td3-noise-clip", "0.4", "--td3-action-noise", "0.2",
               "--td3-policy-delay", "3", "--ik-action-range", "0.05", "--planner-workers", "2",
               "--planner-algorithm", "rrt_star", "--no-planner-simplify", "--invalid-target", "naive"]


def test_the_old_flags_reach_the_nested_groups():
    cfg = resolve_config(GROUP_FLAGS)
    assert cfg.td3 == TD3Settings(target_noise=0.3, noise_clip=0.4, action_noise=0.2, policy_delay=3)
    assert cfg.ik == IKSettings(action_range=0.05)
    task_planner = push2d_preset().planner  # the task's planning constants stay
    assert cfg.planner == dataclasses.replace(task_planner, workers=2, algorithm="rrt_star", simplify=False,
                                              invalid_target="naive")
    assert cfg.planner is cfg.preset.planner
    default = resolve_config([])
    assert (default.td3, default.ik, default.planner) == (TD3Settings(), IKSettings(), task_planner)
    assert (task_planner.workers, task_planner.algorithm, task_planner.simplify, task_planner.invalid_target,
            task_planner.range) == (0, "rrt_connect", True, "backoff", 0.2)
    assert (default.td3.target_noise, default.td3.noise_clip, default.td3.action_noise, default.td3.policy_delay,
            default.ik.action_range) == (0.2, 0.5, 0.1, 2, 0.0)
    assert FLAG_PATHS["batch_size"] == "sac.batch_size"
    assert FLAG_PATHS["invalid_target"] == "preset.planner.invalid_target"
    assert FLAG_PATHS["planner_range"] == "preset.planner.range"
    assert with_flags(default, planner_workers=3, planner_range=0.3, batch_size=64, num_envs=4) == dataclasses.replace(
        default, num_envs=4, preset=default.preset.replace(planner=task_planner.replace(workers=3, range=0.3)),
        sac=dataclasses.replace(default.sac, batch_size=64))


@pytest.mark.parametrize("make, flag", [
    (lambda: TD3Settings(policy_delay=0), "td3_policy_delay must be >= 1 (--td3-policy-delay), got 0"),
    (lambda: TD3Settings(noise_clip=-1.0), "td3_noise_clip must be >= 0 (--td3-noise-clip)"),
    (lambda: TD3Settings(action_noise=float("nan")), "td3_action_noise must be >= 0 (--td3-action-noise)"),
    (lambda: IKSettings(action_range=-0.1), "ik_action_range must be >= 0 (--ik-action-range)"),
    (lambda: PlannerConfig(workers=-1), "planner_workers must be >= 0 (--planner-workers)"),
    (lambda: PlannerConfig(algorithm="prm"), "unknown planner_algorithm 'prm' (--planner-algorithm); valid: "
                                             "rrt_connect, rrt_star"),
    (lambda: PlannerConfig(invalid_target="skip"), "unknown invalid_target 'skip' (--invalid-target)"),
    (lambda: PlannerConfig(time_limit=0.0), "planner_time_limit must be > 0 (--planner-time-limit), got 0.0"),
    (lambda: PlannerConfig(ith_step_size=-0.1), "ith_step_size must be > 0 (--ith-step-size)"),
    (lambda: PlannerConfig(iterations=0), "planner_iterations must be >= 1 (--planner-iterations), got 0"),
])
def test_group_validation_names_the_flag(make, flag):
    with pytest.raises(ValueError, match=flag.replace("(", r"\(").replace(")", r"\)")):
        make()


def test_cli_reports_a_bad_group_value_in_one_line(tmp_path, capsys):
    assert train.main(["--planner-workers", "-2", "--log-dir", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err == "error: planner_workers must be >= 0 (--planner-workers), got -2\n"


def test_nested_config_json_round_trips_through_resume(tmp_path):
    log_dir = tmp_path / "run"
    saved = run_dir.prepare_log_dir(resolve_config(TINY + GROUP_FLAGS[:-2] + ["--log-dir", str(log_dir)]))
    raw = json.loads((log_dir / "config.json").read_text())
    assert raw["td3"] == {"target_noise": 0.3, "noise_clip": 0.4, "action_noise": 0.2, "policy_delay": 3}
    assert raw["ik"] == {"action_range": 0.05}
    assert raw["preset"]["planner"] == {"workers": 2, "algorithm": "rrt_star", "simplify": False,
                                        "invalid_target": "backoff", "time_limit": 0.5, "iterations": 20_000,
                                        "range": 0.3, "ith_step_size": 0.05, "ith_trials": 100,
                                        # reach2d's planning constants (TINY's task)
                                        "contact_threshold": -0.005, "joint_margin": 0.0}
    assert not set(raw) & {"td3_target_noise", "planner_workers", "ik_action_range", "invalid_target", "planner"}
    assert config_from_json(log_dir / "config.json") == dataclasses.replace(saved, resume=False)
    resumed = resolve_config(["--log-dir", str(log_dir), "--resume"])
    assert resumed == dataclasses.replace(saved, resume=True)
    more = resolve_config(["--log-dir", str(log_dir), "--resume", "--planner-workers", "3", "--td3-action-noise",
                           "0.15", "--planner-simplify", "--ik-action-range", "0.1"])
    assert more == dataclasses.replace(saved, resume=True, td3=dataclasses.replace(saved.td3, action_noise=0.15),
                                       ik=IKSettings(action_range=0.1),
                                       preset=saved.preset.replace(planner=saved.planner.replace(workers=3,
                                                                                                 simplify=True)))


def test_config_json_holds_the_q_bound_beside_the_settings_and_loading_ignores_it(tmp_path):
    log_dir = tmp_path / "assembly"
    saved = run_dir.prepare_log_dir(resolve_config(["--env", "sawyer_assembly", "--log-dir", str(log_dir)]))
    raw = json.loads((log_dir / "config.json").read_text())
    # Sawyer Assembly's shaping peaks at 0.4 per step; reward scale 1.0, gamma 0.99: Q <= 40 before any success.
    assert raw["derived"] == {"max_step_reward": 0.4, "q_bound": 40.0}
    assert config_from_json(log_dir / "config.json") == dataclasses.replace(saved, resume=False)
    assert resolve_config(["--log-dir", str(log_dir), "--resume"]) == dataclasses.replace(saved, resume=True)


def test_an_old_flat_config_json_is_a_one_line_error(tmp_path, capsys):
    log_dir = tmp_path / "run"
    run_dir.prepare_log_dir(resolve_config(TINY + ["--log-dir", str(log_dir)]))
    raw = json.loads((log_dir / "config.json").read_text())
    flat = {k: v for k, v in raw.items() if k not in ("td3", "ik", "planner")}
    flat.update(td3_target_noise=0.2, td3_noise_clip=0.5, td3_action_noise=0.1, td3_policy_delay=2,
                ik_action_range=0.0, planner_workers=1, planner_algorithm="rrt_connect", planner_simplify=True,
                invalid_target="backoff")
    (log_dir / "config.json").write_text(json.dumps(flat))
    assert train.main(["--log-dir", str(log_dir), "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --resume: {log_dir / 'config.json'} is the flat config of an older version "
                          f"(ik_action_range, invalid_target, planner_algorithm,") and err.count("\n") == 1, err
    with pytest.raises(evaluate.CheckpointError, match="flat config of an older version"):
        evaluate.load_config(log_dir)


def test_a_config_json_with_a_top_level_planner_group_is_a_one_line_error(tmp_path, capsys):
    # The layout before PlannerConfig: a top-level planner section and the planner constants flat in the preset.
    log_dir = tmp_path / "run"
    run_dir.prepare_log_dir(resolve_config(TINY + ["--log-dir", str(log_dir)]))
    raw = json.loads((log_dir / "config.json").read_text())
    planner = raw["preset"].pop("planner")
    raw["planner"] = {k: planner[k] for k in ("workers", "algorithm", "simplify", "invalid_target")}
    raw["preset"].update(planner_time_limit=1.0, planner_range=0.2, ith_step_size=0.04, ith_trials=100,
                         contact_threshold=-0.0015, joint_margin=0.0)
    (log_dir / "config.json").write_text(json.dumps(raw))
    assert train.main(["--log-dir", str(log_dir), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "of an older version (planner; this version nests them under td3 / ik / preset.planner" in err, err
    assert err.count("\n") == 1, err
    with pytest.raises(evaluate.CheckpointError, match="flat config of an older version"):
        evaluate.load_config(log_dir)


def test_fixed_and_host_only_paths_name_config_fields():
    # Every leaf of a TrainConfig: the flags' paths plus the four fields that have no flag of their own (the SAC
    # copies of the preset's reward scale and critic LayerNorm, the algorithm's discrete actions, the budget).
    leaves = set(FLAG_PATHS.values()) | {"preset.total_steps", "sac.reward_scale", "sac.critic_layer_norm",
                                         "sac.discrete_actions"}
    keyed = {path for path, _ in programs.device_key(resolve_config(TINY))}
    assert set(FIXED_ON_RESUME) <= keyed and set(programs.HOST_ONLY_FIELDS) <= leaves
    assert keyed | set(programs.HOST_ONLY_FIELDS) == leaves and not keyed & set(programs.HOST_ONLY_FIELDS)


def test_device_key_leaves_out_the_host_only_planner_settings():
    base = resolve_config(TINY)
    host = resolve_config(TINY + ["--planner-workers", "3", "--planner-algorithm", "rrt_star", "--invalid-target",
                                  "naive", "--no-planner-simplify", "--seed", "4"])
    assert programs.device_key(host) == programs.device_key(base)
    for flags in (["--td3-policy-delay", "3"], ["--ik-action-range", "0.05"], ["--batch-size", "32"],
                  ["--max-path-len", "30"]):
        assert programs.device_key(resolve_config(TINY + flags)) != programs.device_key(base), flags


def test_every_algo_has_a_registered_agent_and_td3_reads_its_group():
    assert {a.agent for a in ALGORITHMS.values()} <= set(AGENTS)
    cfg = resolve_config(["--algo", "mopa_td3", "--td3-target-noise", "0.3", "--td3-policy-delay", "4"])
    agent = AGENTS[cfg.algorithm.agent]
    assert agent is TD3 and agent.settings == "td3" and agent.eval_deterministic
    made = agent.make_config(cfg.sac, discrete_actions=0, **dataclasses.asdict(getattr(cfg, agent.settings)))
    assert made == TD3Config.from_sac(cfg.sac, target_noise=0.3, noise_clip=0.5, action_noise=0.1, policy_delay=4)
    sac = AGENTS["sac"]
    assert sac.make_config(cfg.sac) is cfg.sac and sac.make_config(cfg.sac, discrete_actions=2).discrete_actions == 2


def test_a_relative_log_dir_is_made_absolute_once_against_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config(["--log-dir", "runs/quickstart"]).log_dir == str(tmp_path / "runs" / "quickstart")
    assert resolve_config([]).log_dir == str(tmp_path / "runs" / "default")
    assert resolve_config(["--log-dir", "~/x"]).log_dir == os.path.expanduser("~/x")
    # `--resume` finds the run from another working directory by the path relative to that one.
    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--log-dir", "a/run"]))
    assert json.loads((tmp_path / "a" / "run" / "config.json").read_text())["log_dir"] == config.log_dir
    monkeypatch.chdir(tmp_path / "a")
    assert resolve_config(["--log-dir", "run", "--resume"]).log_dir == str(tmp_path / "a" / "run")
    assert "(default: runs/default)" in " ".join(build_parser().format_help().split())


@pytest.mark.parametrize("argv, message", [
    (["--env", "nope"], "unknown env 'nope'"),
    (["--algo", "ppo"], "unknown algo 'ppo'"),
    (["--total-steps", "-5"], "total_steps must be >= 0"),
    (["--omega", "1.5"], "omega must be in [0, 1)"),
    (["--dq-mp", "0.05"], "dq_mp must be > dq_step"),
    (["--num-envs", "0"], "num_envs must be >= 1"),
    (["--max-minutes", "-1"], "max_minutes must be >= 0"),
    (["--status-interval-s", "-1"], "status_interval_s must be >= 0"),
    (["--replay-capacity", "10", "--start-steps", "100"],
     "replay_capacity = 10 must be >= batch_size = 256 and >= start_steps = 100"),
    (["--replay-capacity", "5000"], "replay_capacity = 5000 must be >= batch_size = 256 and >= start_steps = 10000"),
    (["--replay-capacity", "100", "--start-steps", "0", "--batch-size", "128"],
     "replay_capacity = 100 must be >= batch_size = 128"),
])
def test_cli_rejects_bad_input(argv, message, tmp_path, capsys):
    rc = train.main(argv + ["--log-dir", str(tmp_path / "x")])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists(), "nothing may be written for a rejected config"


def test_config_resolves_presets_and_overrides():
    cfg = resolve_config(["--env", "sawyer_lift", "--omega", "0.3"])
    assert cfg.preset.omega == 0.3 and cfg.preset.dq_mp == 0.5 and cfg.preset.reuse_m == 15
    assert cfg.steps == 1_500_000 and cfg.sac.reward_scale == 0.5
    assert resolve_config(["--algo", "sac"]).sac.reward_scale == 10.0
    assert resolve_config(["--total-steps", "123"]).steps == 123


@pytest.mark.parametrize("argv, message", [
    (["--algo", "sac", "--no-direct"], "--no-direct needs a MoPA algo"),
    (["--algo", "mopa_sac_discrete", "--no-direct"], "--no-direct needs a MoPA algo"),
    (["--algo", "sac", "--invalid-target", "naive"], "needs a MoPA algo"),
    (["--invalid-target", "lazy"], "unknown invalid_target 'lazy'"),
    (["--env", "push2d", "--no-obstacles"], "push2d has no uncluttered variant"),
    (["--algo", "mopa_sac", "--sac-large-h1"], "applies to sac_large only"),
    (["--algo", "sac_large", "--max-path-len", "4"], "up to 10 sub-steps"),
    (["--algo", "mopa_td3", "--td3-policy-delay", "0"], "td3_policy_delay must be >= 1"),
    (["--algo", "mopa_td3", "--td3-target-noise", "-0.1"], "td3_target_noise must be >= 0"),
])
def test_cli_rejects_bad_algo_flags(argv, message, tmp_path, capsys):
    assert train.main(argv + ["--log-dir", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_mopa_systems_use_the_preset_reward_scale_and_baselines_ten():
    for algo in ("mopa_sac", "mopa_td3", "mopa_sac_discrete"):
        assert resolve_config(["--env", "sawyer_lift", "--algo", algo]).sac.reward_scale == 0.5
    assert resolve_config(["--env", "sawyer_lift", "--algo", "sac_large"]).sac.reward_scale == 10.0


# ---- the Q bound and --physics -------------------------------------------------------------------


def test_the_q_bound_of_a_run_in_config_json():
    # Sawyer Assembly: 0.4 x reward scale 1.0 / (1 - 0.99) = 40; the SAC baseline's reward scale 10: 400.
    assert resolve_config(["--env", "sawyer_assembly"]).q_bound == pytest.approx(40.0)
    assert resolve_config(["--env", "sawyer_assembly", "--algo", "sac"]).q_bound == pytest.approx(400.0)
    assert resolve_config(["--env", "sawyer_lift", "--gamma", "0.9"]).q_bound == pytest.approx(0.5 * 0.5 / 0.1)
    assert resolve_config(["--env", "push2d", "--gamma", "1.0"]).q_bound is None


def test_physics_flag_is_saved_and_builds_the_full_model(tmp_path):
    """`--physics full` (mopa_jax.train) lands in config.json and selects the full simulation model; evaluate's
    `--physics` overrides the saved one."""
    from mopa_jax.envs import make
    from mopa_jax.training.evaluate import build_parser as eval_parser
    from mopa_jax.training.train_config import config_from_json, with_flags

    config = resolve_config(["--env", "sawyer_push", "--physics", "full"])
    assert config.physics == "full"
    path = tmp_path / "config.json"
    path.write_text(config.to_json())
    saved = config_from_json(path)
    assert saved.physics == "full" and with_flags(saved, physics="lean").physics == "lean"
    assert make(saved.env, physics=saved.physics).physics is None and make(saved.env).physics is not None
    assert eval_parser().parse_args(["--checkpoint", "x", "--physics", "full"]).physics == "full"
    with pytest.raises(ValueError, match="physics"):
        resolve_config(["--physics", "fast"])
