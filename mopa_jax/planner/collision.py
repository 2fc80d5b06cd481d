"""State validity for the motion planner: CPU MuJoCo collision checks (paper Sec. 3.5).

The rule is the original's (clvrai/mopa-rl, `motion_planners/src/mujoco_ompl_interface.cpp`,
`MujocoStateValidityChecker::isValid`). A `CollisionChecker` owns its own `MjModel`/`MjData` built from the task's
MJCF (no JAX); a full qpos
is valid iff its limited robot joints are inside their ranges and, after `mj_kinematics` +
`mj_collision` (not `mj_forward`: the planner needs positions only), no contact has
`dist <= contact_threshold` except the task's ignored pairs (a manipulated object against static
scenery). Ignored pairs are resolved once into an (ngeom, ngeom) boolean matrix.

Grasp-aware checking (the paper's "the object is considered part of the robot once it holds it", Sec. 3.5;
the original code has the mechanism, `GlueTransformation` in the same file, but never enables it: its planner
is built with the default `glue_bodies=[]` of `motion_planners/sampling_based_planner.py`, by
`rl/planner_agent.py`): `attach(qpos)` records the attached object's pose in the gripper body's frame; while
attached, every check moves the object's
free joint rigidly with the gripper, ignores object-vs-gripper-subtree contacts (the fingers hold it) and
no longer ignores object-vs-static contacts (the carried object must not pass through the scenery).
"""

from __future__ import annotations

import mujoco
import numpy as np

from mopa_jax.names import name_id
from mopa_jax.planner.spec import PlannerSpec

_LIMIT_TOL = 1e-9


def _geom_name(model: mujoco.MjModel, geom_id: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom_id) or f"geom{geom_id}"


def _body_geoms(model: mujoco.MjModel, body_id: int) -> np.ndarray:
    start, num = model.body_geomadr[body_id], model.body_geomnum[body_id]
    return np.arange(start, start + num) if num > 0 else np.zeros(0, int)


def _subtree_geoms(model: mujoco.MjModel, root_body: int) -> np.ndarray:
    in_subtree = np.zeros(model.nbody, bool)
    in_subtree[root_body] = True
    for b in range(root_body + 1, model.nbody):  # parents always precede children in MuJoCo
        in_subtree[b] = in_subtree[model.body_parentid[b]]
    return np.flatnonzero(in_subtree[model.geom_bodyid])


def _compile(xml: str, excluded_body_pairs) -> mujoco.MjModel:
    """The MjModel of `xml` with a MuJoCo `<exclude>` per body pair: MuJoCo then skips those pairs entirely."""
    if not excluded_body_pairs:
        return mujoco.MjModel.from_xml_string(xml)
    spec = mujoco.MjSpec.from_string(xml)
    for b1, b2 in excluded_body_pairs:
        exclude = spec.add_exclude()
        exclude.bodyname1, exclude.bodyname2 = b1, b2
    return spec.compile()


class CollisionChecker:
    """Validity checks of full or robot-only joint vectors on a private CPU MuJoCo instance.

    Ignored body pairs become MuJoCo `<exclude>`s in the checker's model (their contacts are then never
    computed: on Sawyer Assembly the furniture resting on the table would otherwise cost ~20 contacts per
    check); ignored geom pairs are filtered after `mj_collision` with a boolean matrix. While an object is
    attached a second model is used, in which the object's excludes are dropped (object-vs-static contacts
    count again) and the object-vs-gripper-subtree pairs are excluded instead.

    Attributes:
      model / data: the private MjModel / MjData in use (the attached-object variant while attached).
      robot_qpos_ids: (dof,) qpos indices of the robot joints.
      lower / upper: (dof,) joint limits; (-inf, inf) for unlimited joints.
      num_checks: validity checks done so far (for benchmarking; reset it freely).
    """

    def __init__(self, spec: PlannerSpec):
        self.spec = spec
        plain = mujoco.MjModel.from_xml_string(spec.mjcf_xml)
        self.robot_qpos_ids = np.asarray(spec.robot_qpos_ids, dtype=np.intp)
        limits = np.asarray(spec.joint_limits, dtype=np.float64).reshape(spec.dof, 2)
        self.lower, self.upper = limits[:, 0].copy(), limits[:, 1].copy()
        self.limited = np.isfinite(self.lower) & np.isfinite(self.upper)
        self.threshold = float(spec.contact_threshold)
        self._limit_list = [(i, float(self.lower[i]) - _LIMIT_TOL, float(self.upper[i]) + _LIMIT_TOL)
                            for i in np.flatnonzero(self.limited)]
        ids = self.robot_qpos_ids
        contiguous = len(ids) > 0 and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids)))
        # A slice assignment into MjData.qpos is much cheaper than fancy indexing.
        self._robot_index = slice(int(ids[0]), int(ids[0]) + len(ids)) if contiguous else ids
        self.num_checks = 0

        body = lambda name: name_id(plain, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        geom = lambda name: name_id(plain, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        ngeom = plain.ngeom
        self._ignore_detached = np.zeros((ngeom, ngeom), bool)
        for g1, g2 in spec.ignored_geom_pairs:
            self._ignore_pairs(self._ignore_detached, [geom(g1)], [geom(g2)])
        for b1, b2 in spec.ignored_body_pairs:
            self._ignore_pairs(self._ignore_detached, _body_geoms(plain, body(b1)), _body_geoms(plain, body(b2)))
        body_pairs = [(b1, b2) for b1, b2 in spec.ignored_body_pairs if body(b1) != body(b2)]
        detached_model = _compile(spec.mjcf_xml, body_pairs)
        self._variants = {False: (detached_model, mujoco.MjData(detached_model), self._ignore_detached)}

        self._attached_pose: tuple[np.ndarray, np.ndarray] | None = None
        if spec.attached is not None:
            self._variants[True] = self._setup_attachment(plain, body_pairs)
        self.model, self.data, self._ignore = self._variants[False]

        self._passive = plain.qpos0.copy()
        self._passive_loaded = False
        # Ignored body pairs (and, while attached, the object-vs-hand pairs) are MuJoCo excludes, so only the
        # ignored geom pairs can produce a contact that the ignore matrix lets through.
        self._geom_ignores = bool(spec.ignored_geom_pairs)

    @staticmethod
    def _ignore_pairs(matrix: np.ndarray, geoms_a, geoms_b) -> None:
        a, b = np.asarray(geoms_a, int), np.asarray(geoms_b, int)
        matrix[np.ix_(a, b)] = True
        matrix[np.ix_(b, a)] = True

    def _setup_attachment(self, m: mujoco.MjModel, body_pairs) -> tuple:
        att = self.spec.attached
        self._object_body = name_id(m, mujoco.mjtObj.mjOBJ_BODY, att.object_body)
        self._gripper_body = name_id(m, mujoco.mjtObj.mjOBJ_BODY, att.gripper_body)
        jnt = m.body_jntadr[self._object_body]
        if m.body_jntnum[self._object_body] != 1 or m.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"attached object body {att.object_body!r} must have exactly one free joint")
        self._object_qpos = int(m.jnt_qposadr[jnt])
        self._pose_buf = (np.zeros(3), np.zeros(4))
        object_geoms = _subtree_geoms(m, self._object_body)
        hand_geoms = _subtree_geoms(m, self._gripper_body)
        # While held, the object is robot: drop its ignored pairs, ignore only its contacts with the hand.
        ignore = self._ignore_detached.copy()
        ignore[object_geoms, :] = False
        ignore[:, object_geoms] = False
        self._ignore_pairs(ignore, object_geoms, hand_geoms)
        name = lambda b: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b))  # noqa: E731
        object_bodies = {name(b) for b in m.geom_bodyid[object_geoms]} | {att.object_body}
        hand_bodies = {name(b) for b in m.geom_bodyid[hand_geoms]} | {att.gripper_body}
        pairs = [p for p in body_pairs if not object_bodies & set(p)]
        pairs += [(o, h) for o in sorted(object_bodies) for h in sorted(hand_bodies)]
        model = _compile(self.spec.mjcf_xml, pairs)
        return model, mujoco.MjData(model), ignore

    # ---- passive state and attachment -------------------------------------------------------------

    def set_passive(self, qpos_full: np.ndarray) -> None:
        """Hold the non-robot qpos entries at those of `qpos_full` (nq,) for `is_valid_robot`."""
        self._passive = np.array(qpos_full, dtype=np.float64).reshape(self.model.nq)
        self._passive_loaded = False

    @property
    def attached(self) -> bool:
        return self._attached_pose is not None

    def attach(self, qpos_full: np.ndarray) -> None:
        """Glue `spec.attached`'s object to its gripper body at their relative pose in `qpos_full` (nq,)."""
        if self.spec.attached is None:
            raise ValueError("attach() needs a spec with an `attached` object; this spec has none")
        self.model, self.data, self._ignore = self._variants[True]
        d = self.data
        d.qpos[:] = qpos_full
        self._passive_loaded = False
        mujoco.mj_kinematics(self.model, d)
        inv_pos, inv_quat = np.zeros(3), np.zeros(4)
        mujoco.mju_negPose(inv_pos, inv_quat, d.xpos[self._gripper_body], d.xquat[self._gripper_body])
        rel_pos, rel_quat = np.zeros(3), np.zeros(4)
        mujoco.mju_mulPose(rel_pos, rel_quat, inv_pos, inv_quat,
                           d.xpos[self._object_body], d.xquat[self._object_body])
        self._attached_pose = (rel_pos, rel_quat)

    def detach(self) -> None:
        """Stop moving the object with the gripper (it stays wherever the passive qpos puts it)."""
        if self._attached_pose is not None:
            self._passive_loaded = False
        self._attached_pose = None
        self.model, self.data, self._ignore = self._variants[False]

    # ---- checks -------------------------------------------------------------------------------

    def _collide(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        if self._attached_pose is not None:
            rel_pos, rel_quat = self._attached_pose
            a = self._object_qpos
            pos, quat = self._pose_buf
            mujoco.mju_mulPose(pos, quat, d.xpos[self._gripper_body], d.xquat[self._gripper_body],
                               rel_pos, rel_quat)
            d.qpos[a:a + 3] = pos
            d.qpos[a + 3:a + 7] = quat
            mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)

    def _contacts_ok(self) -> bool:
        if self.data.ncon == 0:
            return True
        contact = self.data.contact
        dist = contact.dist
        if dist.min() > self.threshold:
            return True
        if not self._geom_ignores:  # every ignored pair is a MuJoCo exclude: a deep contact is a collision
            return False
        geom = contact.geom[dist <= self.threshold]
        return bool(self._ignore[geom[:, 0], geom[:, 1]].all())

    def _robot_in_limits(self, q) -> bool:
        # Plain-Python loop: for a handful of joints it is ~10x faster than numpy on tiny arrays, and this
        # runs once per validity check.
        for i, lo, hi in self._limit_list:
            if not lo <= q[i] <= hi:
                return False
        return True

    def is_valid(self, qpos_full: np.ndarray) -> bool:
        """True iff the full state `qpos_full` (nq,) is collision-free (up to the ignored pairs) and in limits."""
        self.num_checks += 1
        qpos_full = np.asarray(qpos_full, dtype=np.float64)
        if not self._robot_in_limits(qpos_full[self.robot_qpos_ids]):
            return False
        self.data.qpos[:] = qpos_full
        self._passive_loaded = False
        self._collide()
        return self._contacts_ok()

    def is_valid_robot(self, q) -> bool:
        """True iff robot joints `q` (dof,), with the passive qpos of `set_passive`, form a valid state."""
        self.num_checks += 1
        if not self._robot_in_limits(q):
            return False
        if not self._passive_loaded:
            self.data.qpos[:] = self._passive
            self._passive_loaded = True
        self.data.qpos[self._robot_index] = q
        self._collide()
        return self._contacts_ok()

    def robot_validity_fn(self, check_limits: bool = True):
        """`is_valid_robot` as a closure over the current model, passive state and grasp (the hot path).

        Same answer as `is_valid_robot` for every `q` (dof,); with `check_limits=False` the caller guarantees
        that `q` is inside the joint limits (OMPL's states are: the space's bounds are the limits). It follows
        `set_passive`; build a new one after `attach` or `detach` (they switch the model).
        """
        model, data, qpos, index = self.model, self.data, self.data.qpos, self._robot_index
        kinematics, collision, contacts_ok = mujoco.mj_kinematics, mujoco.mj_collision, self._contacts_ok
        in_limits = self._robot_in_limits
        if self._attached_pose is not None:
            collide = self._collide
        else:
            def collide():
                kinematics(model, data)
                collision(model, data)

        def is_valid(q) -> bool:
            self.num_checks += 1
            if check_limits and not in_limits(q):
                return False
            if not self._passive_loaded:
                qpos[:] = self._passive
                self._passive_loaded = True
            qpos[index] = q
            collide()
            return data.ncon == 0 or contacts_ok()

        return is_valid

    def robot_to_full(self, q: np.ndarray) -> np.ndarray:
        """The full qpos (nq,) for robot joints `q` (dof,) and the current passive entries."""
        full = self._passive.copy()
        full[self.robot_qpos_ids] = q
        return full

    def colliding_pairs(self, qpos_full: np.ndarray, include_ignored: bool = False) -> list[tuple[str, str]]:
        """Sorted unique geom-name pairs whose contacts make `qpos_full` (nq,) invalid (debug; not counted).

        Each pair is ordered alphabetically. `include_ignored` adds the ignored geom pairs (ignored body
        pairs are MuJoCo excludes: they never produce contacts). While attached, the object's pose in
        `qpos_full` is replaced by its carried pose, as in every check.
        """
        self.data.qpos[:] = np.asarray(qpos_full, dtype=np.float64)
        self._passive_loaded = False
        self._collide()
        pairs = set()
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if c.dist <= self.threshold and (include_ignored or not self._ignore[g1, g2]):
                pairs.add(tuple(sorted((_geom_name(self.model, g1), _geom_name(self.model, g2)))))
        return sorted(pairs)

    def attached_object_qpos(self, q: np.ndarray) -> np.ndarray:
        """The full qpos (nq,) at robot joints `q` (dof,) with the attached object carried along."""
        if self._attached_pose is None:
            return self.robot_to_full(q)
        self.data.qpos[:] = self.robot_to_full(q)
        self._passive_loaded = False
        self._collide()
        return self.data.qpos.copy()
