"""Lean simulation models for MJX: explicit contact pairs, a contact budget and cheaper solver settings.

MJX has no broadphase: every candidate geom pair runs its narrowphase every substep, and every possible
contact of every pair owns a padded slot with 2 (condim - 1) pyramidal constraint rows that the solver
iterates over whether it touches or not (`contact_budget`). The task models of `sawyer_mjcf` keep the
original's collision semantics for the planner; the lean model a task simulates is derived from them:

- All dynamic contacts are switched off (contype = conaffinity = 0) and the pairs worth simulating are
  listed as explicit `<pair>`s, each mapped from a candidate pair of the full model by a task rule that may
  drop it, lower its condim (frictionless condim 1 where friction plays no part, no rolling friction) or
  redirect it to a cheaper stand-in geom (a merged box, a capsule). Friction, solref, solimp and margin of
  each pair are mixed from its two geoms as MuJoCo mixes dynamic contacts (max friction, averaged solref /
  solimp, max margin), so a kept pair has the full model's contact parameters.
- Softer contacts, stated and bounded rather than compensated: MuJoCo (and MJX) raise every contact's solref
  time constant to at least 2 timesteps, so at the Sawyer lean models' 0.01 s a contact is at least 0.02 s
  stiff: the arm's 0.008 s pairs are 2.5x and the objects' 0.001 s pairs (can, peg, furniture) 20x softer
  than at the full model's 0.002 s, where neither is raised. (Stiffer contacts would need a smaller timestep,
  which is what the lean model saves, or disabling MuJoCo's `refsafe` guard, which makes such stiff
  contacts unstable at 0.01 s.) Penetration is deeper, and bounded: with the arm pressed into each obstacle
  by a random policy (CPU MuJoCo, 100 steps per obstacle, four obstacles per task) the deepest lean contact
  is 0.5 mm (Push), 0.8 mm (Lift) and 2.4 mm (Assembly) against 0.7 / 0.1 / 0.6 mm on the full model; on
  the MJX collision-heavy rows of tests/envs/test_lean.py 0.23 / 1.43 / 1.55 mm against 0.67 / 0.14 / 0.10,
  always below `SOFT_CONTACT_DEPTH`, and the episode-mean robot contact force there is within 8 % of the
  full model's (30.8 / 30.3 N, 81.1 / 79.6 N, 3.99 / 3.71 N; the test allows 30 %). 2D Push's lean model runs at the
  full model's
  0.01 s and is not softened.
- `max_contact_points` (MJX keeps the deepest contacts of each condim group) and `max_geom_pairs` (MJX
  keeps the nearest pairs of each collision-function group by bounding-sphere distance) are MJX custom
  numerics. `contact_overflow` detects at run time the substeps where either budget may have dropped a
  touching contact; the trainer counts those env steps in training and in the evaluation episodes (metrics.csv
  `contact_overflow_steps`, `eval_contact_overflow_steps`). The budgets are sized from a worst case: a random
  policy pressing the arm into each obstacle (`mopa_jax.envs.sawyer_mjcf`).
- Timestep, integrator and Newton / line-search iterations come from `LeanPhysics`.

The planner never sees a lean model: `PlannerSpec.mjcf_xml` is always the full model's MJCF.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Callable, Iterable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Deepest penetration (m) a lean model's softer contacts reach in the collision-heavy rows (module docstring).
SOFT_CONTACT_DEPTH = 0.004

_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT, "rk4": mujoco.mjtIntegrator.mjINT_RK4}


@dataclass(frozen=True)
class LeanPhysics:
    """Simulation settings of a lean model (override any field through `make(name, physics=...)`).

    Attributes:
      timestep: physics timestep (s); the env runs round(control_dt / timestep) substeps per env step.
      integrator: "euler", "implicitfast", "implicit" or "rk4".
      iterations / ls_iterations: Newton and line-search iterations.
      tolerance: solver tolerance (early exit; MJX on a batch runs until every env has converged).
      max_contact_points: contact slots per condim group (-1: all).
      max_geom_pairs: narrowphase pairs per collision-function group (-1: all).
    """

    timestep: float
    integrator: str = "implicitfast"
    iterations: int = 4
    ls_iterations: int = 6
    tolerance: float = 1e-6
    max_contact_points: int = -1
    max_geom_pairs: int = -1

    def __post_init__(self):
        if self.integrator not in _INTEGRATORS:
            raise ValueError(f"integrator {self.integrator!r}: choose from {sorted(_INTEGRATORS)}")
        if not self.timestep > 0 or self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError(f"timestep must be > 0 and iterations / ls_iterations >= 1, got {self}")

    def replace(self, **kw) -> "LeanPhysics":
        return dataclasses.replace(self, **kw)



def resolve_physics(physics: "str | LeanPhysics | dict", default: LeanPhysics) -> LeanPhysics | None:
    """The task builders' `physics` argument: "lean" (the task's `default`), "full" (None: simulate the
    full model), a `LeanPhysics`, or a dict of `LeanPhysics` fields overriding the task's default."""
    if isinstance(physics, LeanPhysics):
        return physics
    if isinstance(physics, dict):
        unknown = sorted(set(physics) - {f.name for f in dataclasses.fields(LeanPhysics)})
        if unknown:
            raise ValueError(f"unknown physics field(s) {unknown}; valid: "
                             f"{[f.name for f in dataclasses.fields(LeanPhysics)]}")
        return default.replace(**physics)
    if physics == "lean":
        return default
    if physics == "full":
        return None
    raise ValueError(f"physics={physics!r}: use 'lean', 'full', a LeanPhysics or a dict of its fields")


@dataclass(frozen=True)
class GeomInfo:
    """What a pair rule knows about one geom of a candidate pair (names are the full model's)."""

    name: str
    body: str
    kind: str  # "robot", "object" or "static"
    condim: int


# rule(a, b) -> [(lean geom 1, lean geom 2, condim), ...]; [] drops the pair.
PairRule = Callable[[GeomInfo, GeomInfo], list[tuple[str, str, int]]]


def candidate_pairs(m: mujoco.MjModel) -> list[tuple[int, int]]:
    """Geom pairs MJX would collide in `m` (its filters, excludes and explicit pairs)."""
    from mujoco.mjx._src import collision_driver

    return [(int(a), int(b)) for a, b, _ in collision_driver.geom_pairs(m)]


def _subtree(m: mujoco.MjModel, root: int) -> set[int]:
    out = {root}
    for b in range(root + 1, m.nbody):
        if int(m.body_parentid[b]) in out:
            out.add(b)
    return out


def geom_kinds(m: mujoco.MjModel, robot_root: str, objects: Iterable[str]) -> list[str]:
    """Per geom of `m`: "robot" (body under `robot_root`), "object" (body under one of `objects`) or "static"."""
    robot = _subtree(m, m.body(robot_root).id)
    obj: set[int] = set()
    for name in objects:
        obj |= _subtree(m, m.body(name).id)
    return ["robot" if int(b) in robot else "object" if int(b) in obj else "static" for b in m.geom_bodyid]


def lean_xml(full_xml: str, rule: PairRule, physics: LeanPhysics, kinds: Callable[[mujoco.MjModel], list[str]],
             edit: Callable[[mujoco.MjSpec], None] | None = None) -> str:
    """The lean MJCF of `full_xml`: `edit`ed geoms, explicit pairs from `rule`, `physics` options.

    Args:
      full_xml: the full model (its candidate pairs are what `rule` maps).
      rule: maps each candidate pair (two `GeomInfo`) to the explicit pairs that stand for it.
      physics: timestep, integrator, iterations, contact budget.
      kinds: geom kinds of the full model (see `geom_kinds`).
      edit: changes the spec before the pairs are written (add stand-in geoms, change geom types); names of
        existing geoms must stay, so that the env's id look-ups mean the same geoms.
    """
    full = mujoco.MjModel.from_xml_string(full_xml)
    kind = kinds(full)

    def info(g: int) -> GeomInfo:
        return GeomInfo(name=full.geom(g).name, body=full.body(int(full.geom_bodyid[g])).name, kind=kind[g],
                        condim=int(full.geom_condim[g]))

    pairs: dict[tuple[str, str], int] = {}
    for g1, g2 in candidate_pairs(full):
        for a, b, condim in rule(info(g1), info(g2)):
            key = (a, b) if (b, a) not in pairs else (b, a)
            pairs[key] = max(condim, pairs.get(key, 0))

    spec = mujoco.MjSpec.from_string(full_xml)
    if edit is not None:
        edit(spec)
    for g in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_GEOM):
        g.contype, g.conaffinity = 0, 0
    spec.option.timestep = physics.timestep
    spec.option.integrator = _INTEGRATORS[physics.integrator]
    spec.option.iterations = physics.iterations
    spec.option.ls_iterations = physics.ls_iterations
    spec.option.tolerance = physics.tolerance
    lean = spec.compile()  # geom parameters after the edits, for the pair mixing
    for (a, b), condim in pairs.items():
        ga, gb = lean.geom(a), lean.geom(b)
        spec.add_pair(geomname1=a, geomname2=b, condim=condim,
                      friction=list(np.maximum(ga.friction, gb.friction)[[0, 0, 1, 2, 2]]),
                      solref=list(_mix_solref(ga.solref, gb.solref)), solimp=list(0.5 * (ga.solimp + gb.solimp)),
                      margin=float(max(ga.margin[0], gb.margin[0])), gap=float(max(ga.gap[0], gb.gap[0])))
    for name, value in (("max_contact_points", physics.max_contact_points),
                        ("max_geom_pairs", physics.max_geom_pairs)):
        if value > 0:
            spec.add_numeric(name=name, data=[float(value)])
    return spec.to_xml()


def _mix_solref(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """MuJoCo's default (average) mixing of two geoms' solref."""
    return 0.5 * (r1 + r2) if r1[0] > 0 and r2[0] > 0 else np.minimum(r1, r2)


def _numeric(m: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    return int(m.numeric_data[i]) if i >= 0 else -1


def contact_budget(m: mujoco.MjModel) -> dict[str, int]:
    """What MJX evaluates every substep for model `m`: candidate pairs, narrowphase pairs, contact slots, rows.

    Uses MJX's own pair grouping (`mujoco.mjx._src.collision_driver`, a private module: re-check on MJX
    upgrades) and its `max_geom_pairs` / `max_contact_points` caps.
    """
    from mujoco.mjx._src import collision_driver

    groups = collision_driver._geom_groups(m)
    mgp = _numeric(m, "max_geom_pairs")
    pairs = sum(len(v) for v in groups.values())
    narrow = 0
    for key, members in groups.items():
        capped = mgp > -1 and not set(key.types) & collision_driver._GEOM_NO_BROADPHASE
        narrow += min(len(members), mgp) if capped else len(members)
    dims = collision_driver.make_condim(m)
    rows = int(sum(max(2 * (int(c) - 1), 1) for c in dims))
    return {"pairs": pairs, "narrowphase_pairs": narrow, "contacts": int(len(dims)), "rows": rows}


def overflow_detector(m: mujoco.MjModel) -> Callable[..., jax.Array]:
    """A function `(mjx.Data) -> () bool`: may the contact budget of `m` have dropped a touching contact?

    True when, after a substep's collision, every kept slot of a truncated condim group is touching (the
    deepest `max_contact_points` are kept, so a further touching contact may be lost), or more pairs of a
    capped collision-function group have overlapping bounding spheres than `max_geom_pairs` keeps (the
    narrowphase ran on the nearest ones only). Always False for a model without a budget.
    """
    from mujoco.mjx._src import collision_driver

    mcp, mgp = _numeric(m, "max_contact_points"), _numeric(m, "max_geom_pairs")
    groups = collision_driver._geom_groups(m)
    capped = [np.array([(g1, g2) for g1, g2, _ in v], np.int32) for k, v in groups.items()
              if mgp > -1 and len(v) > mgp and not set(k.types) & collision_driver._GEOM_NO_BROADPHASE]
    # Slot ranges of the condim groups that max_contact_points truncates.
    dims = collision_driver.make_condim(m)
    full_dims = np.array([]) if mcp < 0 else collision_driver.make_condim(uncapped(m, ("max_contact_points",)))
    slices = []
    if mcp > -1:
        start = 0
        for c in sorted(set(dims.tolist())):
            n = int(np.sum(dims == c))
            if int(np.sum(full_dims == c)) > n:
                slices.append((start, n))
            start += n
    rbound = jnp.asarray(m.geom_rbound, jnp.float32)

    def detect(d) -> jax.Array:
        hit = jnp.zeros((), bool)
        contact = d._impl.contact
        for start, n in slices:
            seg = slice(start, start + n)
            hit |= jnp.all(contact.dist[seg] < contact.includemargin[seg])
        for pairs in capped:
            p1, p2 = d.geom_xpos[pairs[:, 0]], d.geom_xpos[pairs[:, 1]]
            gap = jnp.linalg.norm(p1 - p2, axis=-1) - rbound[pairs[:, 0]] - rbound[pairs[:, 1]]
            hit |= jnp.sum(gap <= 0) > mgp
        return hit

    return detect


_UNCAPPED: dict[tuple, tuple[mujoco.MjModel, mujoco.MjModel]] = {}  # keeps m alive: ids stay unique


def uncapped(m: mujoco.MjModel, names: tuple[str, ...] = ("max_contact_points", "max_geom_pairs")) -> mujoco.MjModel:
    """A copy of `m` (MjModel copies are deep) without MJX's contact caps `names`, e.g. for `mjx.put_data`
    of a CPU MuJoCo state, which may hold more contacts than the capped MJX slots (cached per model)."""
    key = (id(m), names)
    if key not in _UNCAPPED:
        mc = copy.copy(m)
        for name in names:
            i = mujoco.mj_name2id(mc, mujoco.mjtObj.mjOBJ_NUMERIC, name)
            if i >= 0:
                mc.numeric_data[i] = -1
        _UNCAPPED[key] = (m, mc)
    return _UNCAPPED[key][1]
