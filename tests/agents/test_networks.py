"""The critics' LayerNorm option (`networks.TwinQModule(layer_norm=True)`, `--critic-layer-norm`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.agents import networks as nets
from mopa_jax.agents import sac
from mopa_jax.training.train_config import FIXED_ON_RESUME, resolve_config

OBS_SIZE, ACTION_SIZE, HIDDEN = 6, 3, (32, 32)


def _q(layer_norm: bool, obs: jax.Array, action: jax.Array, key=jax.random.key(0)):
    module = nets.TwinQModule(hidden=HIDDEN, layer_norm=layer_norm)
    params = module.init(key, obs[:1], action[:1])
    return params, module.apply(params, obs, action)


def _inputs(scale: float):
    k_obs, k_act = jax.random.split(jax.random.key(1))
    obs = scale * jax.random.normal(k_obs, (16, OBS_SIZE))
    action = jax.random.uniform(k_act, (16, ACTION_SIZE), minval=-1.0, maxval=1.0)
    return obs, action


def test_layer_norm_critics_have_norm_parameters_and_the_plain_ones_none():
    obs, action = _inputs(1.0)
    ln, _ = _q(True, obs, action)
    plain, _ = _q(False, obs, action)
    for i in range(2):
        torso = ln["params"][f"q{i}_torso"]
        assert sorted(k for k in torso if k.startswith("LayerNorm")) == ["LayerNorm_0", "LayerNorm_1"]
        assert torso["LayerNorm_0"]["scale"].shape == (HIDDEN[0],)
        assert not any(k.startswith("LayerNorm") for k in plain["params"][f"q{i}_torso"])
    # The Dense layers are the same shapes and initialisation either way (same key): only the norms are added.
    assert jax.tree.map(jnp.shape, plain["params"]["q0_torso"]["Dense_0"]) == jax.tree.map(
        jnp.shape, ln["params"]["q0_torso"]["Dense_0"])
    np.testing.assert_array_equal(plain["params"]["q0_out"]["kernel"], ln["params"]["q0_out"]["kernel"])


@pytest.mark.parametrize("scale", [1.0, 1e3, 1e6])
def test_layer_norm_bounds_q_by_the_output_layer_whatever_the_input(scale):
    """|Q| <= ||w_out|| * ||relu(LN(z))|| + |b_out|, and ||LN(z)|| <= ||gamma||_inf sqrt(width) + ||beta||."""
    obs, action = _inputs(scale)
    params, q = _q(True, obs, action)
    for i in range(2):
        out = params["params"][f"q{i}_out"]
        norm = params["params"][f"q{i}_torso"][f"LayerNorm_{len(HIDDEN) - 1}"]
        h_bound = (float(jnp.max(jnp.abs(norm["scale"]))) * np.sqrt(HIDDEN[-1])
                   + float(jnp.linalg.norm(norm["bias"])))
        bound = float(jnp.linalg.norm(out["kernel"])) * h_bound + float(jnp.abs(out["bias"][0]))
        assert float(jnp.max(jnp.abs(q[:, i]))) <= bound * (1 + 1e-5)


def test_without_layer_norm_q_grows_with_the_input_and_with_it_it_does_not():
    q_plain = [float(jnp.max(jnp.abs(_q(False, *_inputs(s))[1]))) for s in (1.0, 1e4)]
    q_ln = [float(jnp.max(jnp.abs(_q(True, *_inputs(s))[1]))) for s in (1.0, 1e4)]
    assert q_plain[1] > 100 * q_plain[0]
    assert q_ln[1] < 10 * q_ln[0]


def test_sac_and_td3_build_their_critics_with_the_config_flag():
    from mopa_jax.agents import td3

    config = sac.SACConfig(hidden=HIDDEN, critic_layer_norm=True)
    assert sac.make_networks(config, OBS_SIZE, ACTION_SIZE).q.layer_norm
    assert not sac.make_networks(sac.SACConfig(hidden=HIDDEN), OBS_SIZE, ACTION_SIZE).q.layer_norm
    assert td3.make_networks(td3.TD3Config.from_sac(config), OBS_SIZE, ACTION_SIZE).q.layer_norm
    state = sac.init_sac_state(jax.random.key(0), config, OBS_SIZE, ACTION_SIZE)
    assert "LayerNorm_0" in state.q_params["params"]["q0_torso"]
    assert "LayerNorm_0" not in state.policy_params["params"]["MLPTorso_0"], "the actor has no norm"


@pytest.mark.parametrize("env, on", [("reach2d", True), ("sawyer_push", True), ("sawyer_assembly", True),
                                     ("sawyer_lift", False), ("push2d", False)])
def test_the_task_presets_choose_the_critic_and_the_flag_overrides_them(env, on):
    assert resolve_config(["--env", env]).sac.critic_layer_norm is on
    assert resolve_config(["--env", env, "--algo", "sac"]).sac.critic_layer_norm is on, "the baseline too"
    flipped = resolve_config(["--env", env, "--no-critic-layer-norm" if on else "--critic-layer-norm"])
    assert flipped.sac.critic_layer_norm is (not on) and flipped.preset.critic_layer_norm is (not on)
    assert "preset.critic_layer_norm" in FIXED_ON_RESUME, "a resumed run keeps its critics' parameter tree"
