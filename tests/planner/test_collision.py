"""CollisionChecker on push2d against an independent plain-MuJoCo rule, plus ignored pairs, limits, grasp."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from mopa_jax.planner import CollisionChecker


def _reference_valid(spec, m, d, qpos) -> bool:
    """The original's rule (clvrai/mopa-rl, `motion_planners/src/mujoco_ompl_interface.cpp`,
    `MujocoStateValidityChecker::isValid`) with mj_forward and name lookups per contact."""
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    ignored = {frozenset(p) for p in spec.ignored_geom_pairs}
    for c in d.contact:
        names = frozenset(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(g)) for g in c.geom)
        if c.dist <= spec.contact_threshold and names not in ignored:
            return False
    q = qpos[list(spec.robot_qpos_ids)]
    lim = np.asarray(spec.joint_limits)
    finite = np.isfinite(lim[:, 0])
    return bool(np.all(q[finite] >= lim[finite, 0]) and np.all(q[finite] <= lim[finite, 1]))


def test_matches_reference_rule_on_random_states(push2d_spec, push2d_qpos):
    checker = CollisionChecker(push2d_spec)
    m = mujoco.MjModel.from_xml_string(push2d_spec.mjcf_xml)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    valid = []
    for _ in range(300):
        qpos = push2d_qpos.copy()
        qpos[:4] = rng.uniform(-3.3, 3.3, 4)
        expected = _reference_valid(push2d_spec, m, d, qpos)
        assert checker.is_valid(qpos) == expected, qpos
        checker.set_passive(push2d_qpos)
        assert checker.is_valid_robot(qpos[:4].tolist()) == expected
        valid.append(expected)
    assert 0.05 < np.mean(valid) < 0.95  # both outcomes exercised
    assert checker.num_checks == 600


def test_fast_validity_fn_matches_is_valid_robot(push2d_spec, push2d_qpos, grasp_spec):
    """The hot-path closure gives is_valid_robot's answer: with ignored geom pairs (push2d), without limit
    checks inside the limits, and while an object is attached (ignored pairs as MuJoCo excludes only)."""
    rng = np.random.default_rng(1)
    checker = CollisionChecker(push2d_spec)
    checker.set_passive(push2d_qpos)
    fast, unchecked = checker.robot_validity_fn(), checker.robot_validity_fn(check_limits=False)
    answers = []
    for _ in range(300):
        q = rng.uniform(-3.3, 3.3, 4).tolist()
        answers.append(checker.is_valid_robot(q))
        assert fast(q) == answers[-1]
        inside = np.clip(q, -3.0, 3.0).tolist()
        assert unchecked(inside) == checker.is_valid_robot(inside)
    assert 0.05 < np.mean(answers) < 0.95
    grasp = CollisionChecker(grasp_spec)
    qpos = grasp.model.qpos0.copy()
    grasp.set_passive(qpos)
    grasp.attach(qpos)
    carried = grasp.robot_validity_fn()
    for q in rng.uniform(-2.6, 2.6, (100, 2)).tolist():
        assert carried(q) == grasp.is_valid_robot(q)
    assert not carried([np.pi / 4, 0.0])  # the carried box in the post


def test_ignored_pairs_and_robot_object_contacts(push2d_spec, push2d_qpos):
    checker = CollisionChecker(push2d_spec)
    qpos = push2d_qpos.copy()
    qpos[6:8] = (-0.30, 0.04)  # box inside obstacle5: an ignored (object, static) pair
    assert checker.colliding_pairs(qpos) == []
    assert checker.colliding_pairs(qpos, include_ignored=True) == [("box", "obstacle5_geom")]
    assert checker.is_valid(qpos)
    qpos[6:8] = (0.2, 0.0)  # box on link1/link2 at the zero pose: robot-object contact counts
    assert not checker.is_valid(qpos)
    assert any("box" in pair for pair in checker.colliding_pairs(qpos))


def test_a_missing_ignored_body_is_named(push2d_spec):
    spec = dataclasses.replace(push2d_spec, ignored_body_pairs=(("box", "no_such_body"),))
    with pytest.raises(ValueError, match="no body named 'no_such_body' in the model"):
        CollisionChecker(spec)


def test_joint_limits(push2d_spec, push2d_qpos):
    checker = CollisionChecker(push2d_spec)
    checker.set_passive(push2d_qpos)
    assert checker.is_valid_robot([0.0, 0.0, 0.0, 0.0])
    assert not checker.is_valid_robot([0.0, 0.0, 0.0, 3.01])      # joint3 limit is 3.0
    assert checker.is_valid_robot([2 * np.pi, 0.0, 0.0, 0.0])       # joint0 is unlimited


def test_attach_needs_an_attached_object(push2d_spec, push2d_qpos):
    with pytest.raises(ValueError, match="attached"):
        CollisionChecker(push2d_spec).attach(push2d_qpos)


def test_attached_object_moves_rigidly_and_counts_as_robot(grasp_spec):
    checker = CollisionChecker(grasp_spec)
    qpos = checker.model.qpos0.copy()
    checker.set_passive(qpos)
    checker.attach(qpos)
    carried = checker.attached_object_qpos(np.array([np.pi / 2, 0.0]))
    np.testing.assert_allclose(carried[2:5], [0.0, 0.67, 0.0], atol=1e-9)
    # Shoulder at pi/4: the carried box is inside the post (object-vs-static is not ignored while held).
    assert not checker.is_valid_robot([np.pi / 4, 0.0])
    assert [("box", "post")] == checker.colliding_pairs(checker.attached_object_qpos(np.array([np.pi / 4, 0.0])))
    checker.detach()
    assert checker.is_valid_robot([np.pi / 4, 0.0])  # the box stays behind; the bare arm clears the post
    # Loose, the box may rest against the post: (box, world) is an ignored body pair of this spec.
    inside = qpos.copy()
    inside[2:5] = (0.4667, 0.4667, 0.0)
    assert checker.is_valid(inside) and checker.colliding_pairs(inside) == []
    checker.attach(inside)
    assert not checker.is_valid(inside)
    checker.detach()
    np.testing.assert_allclose(checker.attached_object_qpos(np.array([np.pi / 2, 0.0]))[2:5], [0.67, 0.0, 0.0])
