"""Our Sawyer MJCF (mopa_jax/envs/sawyer_mjcf.py): kinematics, masses, primitives, MJX support, pair pruning."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mopa_jax.envs import sawyer_assembly, sawyer_lift, sawyer_push
from mopa_jax.envs.sawyer_mjcf import contact_budget

XMLS = {
    "sawyer_push": sawyer_push.push_xml,
    "sawyer_lift": sawyer_lift.lift_xml,
    "sawyer_assembly": sawyer_assembly.assembly_xml,
}
INIT = {
    "sawyer_push": sawyer_push.INIT_ARM_QPOS,
    "sawyer_lift": sawyer_lift.INIT_ARM_QPOS,
    "sawyer_assembly": sawyer_assembly.INIT_ARM_QPOS,
}
# World positions at the initial arm pose, from the original XMLs (clvrai/mopa-rl,
# env/assets/xml/sawyer_*_obstacle.xml).
SITES = {
    "sawyer_push": {"grip_site": (1.008, 0.1602, 1.3842)},
    "sawyer_lift": {"grip_site": (1.0536, -0.0315, 1.366)},
    "sawyer_assembly": {"grip_site": (0.836, 0.5605, 1.0725), "pegHead": (1.0065, 0.3899, 1.0913),
                        "hole": (0.6998, -0.45, 0.8597), "hole_bottom": (0.6998, -0.45, 0.8397)},
}
# Candidate pairs MJX evaluates every substep, after pruning (upper bounds; see contact_budget).
MAX_PAIRS = {"sawyer_push": 150, "sawyer_lift": 200, "sawyer_assembly": 350}


def _model(name: str, **kw) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(XMLS[name](**kw))


def _kinematics(m: mujoco.MjModel, q) -> mujoco.MjData:
    d = mujoco.MjData(m)
    d.qpos[:7] = q
    mujoco.mj_kinematics(m, d)
    return d


@pytest.mark.parametrize("name", list(XMLS))
def test_initial_pose_matches_original(name):
    d = _kinematics(m := _model(name), INIT[name])
    for site, pos in SITES[name].items():
        np.testing.assert_allclose(d.site(site).xpos, pos, atol=1e-3, err_msg=f"{name} {site}")
    assert m.nq == {"sawyer_push": 18, "sawyer_lift": 16, "sawyer_assembly": 16}[name]  # no ghost robots


@pytest.mark.parametrize("name", list(XMLS))
def test_primitives_only_and_mjx_accepts(name):
    for kw in ({}, {"obstacles": False}) if name != "sawyer_push" else ({},):
        m = _model(name, **kw)
        colliding = (m.geom_contype | m.geom_conaffinity) > 0
        types = {mujoco.mjtGeom(t) for t in m.geom_type[colliding]}
        assert types <= {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
                         mujoco.mjtGeom.mjGEOM_BOX}, types
        assert m.nmesh == 0
        mjx.put_model(m)


def test_masses_follow_tasks_md():
    m = _model("sawyer_assembly")
    for body, mass in {"right_l4": 3.613, "right_l5": 1.843, "right_l6": 0.833, "4_part4": 1.59, "peg": 0.061}.items():
        assert m.body(body).mass[0] == pytest.approx(mass, rel=1e-6)
    assert _model("sawyer_lift").body("cube").mass[0] == pytest.approx(0.0157, abs=1e-4)
    assert _model("sawyer_push").body("cube").mass[0] == pytest.approx(0.0648, abs=1e-4)


@pytest.mark.parametrize("name", list(XMLS))
def test_pair_pruning_budget(name):
    pruned, full = contact_budget(_model(name)), contact_budget(_model(name, prune=False))
    assert pruned["pairs"] <= MAX_PAIRS[name] and pruned["pairs"] < full["pairs"]
    assert pruned["rows"] < full["rows"]


@pytest.mark.parametrize("name", list(XMLS))
def test_excluded_pairs_never_come_close(name):
    """Independent re-check of the pruning rule: 20000 random joint configurations, 1 cm margin."""
    pruned, full = _model(name), _model(name, prune=False)
    kept = {(min(a, b), max(a, b)) for a, b in _body_pairs(pruned)}
    full.geom_margin[:] = 0.01
    d = mujoco.MjData(full)
    rng = np.random.default_rng(12345)
    lo, hi = full.jnt_range[:7].T
    fingers = [full.jnt_qposadr[full.joint(j).id] for j in ("rc_close", "lc_close")]
    flo, fhi = full.jnt_range[full.joint("rc_close").id]
    close = set()
    for _ in range(20000):
        d.qpos[:7] = rng.uniform(lo, hi)
        d.qpos[fingers] = rng.uniform(flo, fhi, 2)
        mujoco.mj_kinematics(full, d)
        mujoco.mj_collision(full, d)
        for g1, g2 in d.contact.geom[: d.ncon]:
            b1, b2 = full.geom_bodyid[g1], full.geom_bodyid[g2]
            close.add((min(b1, b2), max(b1, b2)))
    pruned_away = close - kept
    assert not pruned_away, [(full.body(a).name, full.body(b).name) for a, b in pruned_away]


def _body_pairs(m: mujoco.MjModel):
    from mujoco.mjx._src import collision_driver

    return {(int(m.geom_bodyid[a]), int(m.geom_bodyid[b])) for a, b, _ in collision_driver.geom_pairs(m)}
