"""Scripted pick-and-place experts for LIBERO, driven through the OSC keypoint executor.

LIBERO-Spatial and LIBERO-Object are "pick X, place it on / in Y" tasks. The expert reads the goal
from the task's BDDL file (LIBERO's own parser, :func:`parse_goal`: e.g. ``(On bowl plate)``), the
object boxes from the simulator, and plans keyposes that fit the object:

- a bowl or ramekin (hollow, wider than the gripper) by its rim: the fingers straddle the wall on
  the side along the fingers' closing axis (world y at the Panda's home yaw), 1.5 cm below the top;
- anything else (a box, a can, a bottle) from above, at its centre, turned by 90 degrees when the
  object is narrower along x than along y (the fingers close across the narrow side).

The keyposes (grasp, lift, carry above the target, lower, release, retreat) go through
:class:`pointact.envs.libero.executor.LiberoExecutor`, which approaches the grasp from above. A lowered
object that stops on the target above the planned height (it slipped in the fingers) is released
where the hand stopped. Goals with
several ``On`` / ``In`` predicates compose one pick-and-place after the other, so the same expert
also covers the LIBERO-Goal and LIBERO-10 tasks made only of these (:func:`pick_place_goals`
refuses the others: opening a drawer, turning on a stove, ...).

Initial states are drawn the way LIBERO draws them: the task's placement samplers
(``env.reset()`` without a fixed init state), seeded through numpy's global generator, which the
samplers use (:meth:`LiberoEnv.reset_sampled`). :func:`layout_distance_m` measures how far a
drawn layout is from a standard evaluation init state (the largest displacement of any movable
object); the collector keeps only layouts farther than :data:`MIN_LAYOUT_DISTANCE_M` from all 50.
The drawn layouts come from the same regions as the standard ones (as LIBERO's own
demonstrations did): they are other states of the same distribution, not a held-out region.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointact.envs.executor import ExecutorError, KeyPose
from pointact.envs.libero.env import NOOP_ACTION, LiberoEnv
from pointact.envs.libero.executor import LiberoExecutorConfig

logger = logging.getLogger(__name__)

#: A drawn layout counts as a standard one when no movable object is farther than this from its
#: position in that standard init state (metres). LIBERO's placement regions are a few
#: centimetres wide, and the 50 standard layouts of a task lie close together: 2.5 mm apart at the
#: closest in LIBERO-Object task 0 (median nearest neighbour 5.8 mm), 9.2 mm in LIBERO-Spatial
#: task 0. 2 mm is below both, so a layout within it is a copy of a standard one.
MIN_LAYOUT_DISTANCE_M = 0.002
#: Object categories grasped by the rim (hollow, wider than the 8 cm Panda gripper).
RIM_GRASP_CATEGORIES = ("bowl", "ramekin")
_RELATIONS = ("on", "in")


class UnsupportedTaskError(ValueError):
    """The task's goal is not a sequence of pick-and-place predicates (``On`` / ``In``)."""


@dataclass(frozen=True)
class PickPlaceGoal:
    """One goal predicate ``(relation obj target)``: put the movable ``obj`` on / in ``target`` (an
    object, or a fixture region such as ``flat_stove_1_cook_region``)."""

    relation: str
    obj: str
    target: str


def parse_goal(bddl_path: str) -> list[list[str]]:
    """The goal predicates of a BDDL file, lower-case, as parsed by LIBERO (``[["on", "a", "b"], ...]``)."""
    from pointact.envs.libero.env import require_libero

    require_libero()
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    goal = robosuite_parse_problem(bddl_path)["goal_state"]
    return [[str(t).lower() for t in pred] for pred in goal]


def pick_place_goals(bddl_path: str) -> list[PickPlaceGoal]:
    """The task's goal as pick-and-place steps, in BDDL order; :class:`UnsupportedTaskError` otherwise."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    parsed = robosuite_parse_problem(bddl_path)
    movable = {name for names in parsed["objects"].values() for name in names}  # {category: [names]}
    goals = []
    for pred in parse_goal(bddl_path):
        if len(pred) != 3 or pred[0] not in _RELATIONS or pred[1] not in movable:
            raise UnsupportedTaskError(
                f"{bddl_path}: goal predicate {pred} is not (On|In movable_object target); the scripted "
                "expert only composes pick-and-place steps")
        goals.append(PickPlaceGoal(pred[0], pred[1], pred[2]))
    if not goals:
        raise UnsupportedTaskError(f"{bddl_path} has no goal predicates")
    return goals


# --------------------------------------------------------------------------- scene geometry
def _subtree_geoms(model: Any, root_body: int, collision_only: bool = True) -> np.ndarray:
    """Indices of the geoms of ``root_body`` and its descendants (collision geoms only by default)."""
    body = np.arange(model.nbody)
    inside = body == root_body
    for b in range(model.nbody):  # parents precede children in MuJoCo's body order
        if b != root_body and inside[model.body_parentid[b]]:
            inside[b] = True
    geoms = np.flatnonzero(inside[model.geom_bodyid])
    if collision_only:
        coll = geoms[(model.geom_contype[geoms] != 0) | (model.geom_conaffinity[geoms] != 0)]
        geoms = coll if coll.size else geoms
    return geoms


def body_box(env: LiberoEnv, body_name: str) -> tuple[np.ndarray, np.ndarray]:
    """World-frame axis-aligned box ``(lo (3,), hi (3,))`` metres of a body's subtree of geoms."""
    model, data = env.sim.model._model, env.sim.data._data
    import mujoco

    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    if bid < 0:
        raise ValueError(f"{env.task_name}: no body {body_name!r} in the scene")
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    pts = []
    for g in _subtree_geoms(model, bid):
        center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        R = data.geom_xmat[g].reshape(3, 3)
        pts.append(data.geom_xpos[g] + (center + signs * half) @ R.T)
    if not pts:
        raise ValueError(f"{env.task_name}: body {body_name!r} has no geoms")
    allp = np.concatenate(pts)
    return allp.min(0), allp.max(0)


def _object(env: LiberoEnv, name: str):
    return env._env.env.objects_dict.get(name) or env._env.env.fixtures_dict.get(name)


def object_box(env: LiberoEnv, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World box of a scene object (movable object or fixture) by its BDDL name."""
    obj = _object(env, name)
    if obj is None:
        raise ValueError(f"{env.task_name}: no object {name!r}")
    return body_box(env, obj.root_body)


def target_point(env: LiberoEnv, target: str) -> tuple[np.ndarray, float]:
    """``(centre xy (2,), support z)`` of a place target: an object's box top, or a fixture region's site."""
    if _object(env, target) is not None:
        lo, hi = object_box(env, target)
        return (lo[:2] + hi[:2]) / 2, float(hi[2])
    try:
        site = env.sim.model.site_name2id(target)
    except ValueError as err:
        raise ValueError(f"{env.task_name}: place target {target!r} is neither an object nor a region site") from err
    xyz = np.asarray(env.sim.data.site_xpos[site], np.float64)
    return xyz[:2].copy(), float(xyz[2])


def movable_positions(env: LiberoEnv, state: np.ndarray) -> np.ndarray:
    """Positions (K, 3) of the K movable objects (free joints) in the flattened MuJoCo ``state``."""
    model = env.sim.model._model
    import mujoco

    qpos = np.asarray(state, np.float64)[1 : 1 + model.nq]
    adr = [model.jnt_qposadr[j] for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return np.stack([qpos[a : a + 3] for a in adr]) if adr else np.zeros((0, 3))


def layout_distance_m(env: LiberoEnv, state: np.ndarray, standard: np.ndarray) -> np.ndarray:
    """For each of the (N, D) ``standard`` states: the largest displacement (m) of any movable object
    between it and ``state``; shape (N,)."""
    mine = movable_positions(env, state)
    return np.array([float(np.max(np.linalg.norm(mine - movable_positions(env, s), axis=1), initial=0.0))
                     for s in standard])


# --------------------------------------------------------------------------- planning
@dataclass(frozen=True)
class ExpertConfig:
    """Keypose geometry of the scripted expert (metres).

    Attributes:
        rim_depth_m: rim grasps close this far below the object's top.
        top_grasp_depth_m: top grasps close this far below the top (at most 60 % of the height).
        lift_clearance_m: carried objects clear the place target's top by this much.
        release_height_m: the carried object's bottom is released this far above the target's top.
        retreat_m: after the release the hand rises this far.
        settle_steps: hold steps after the last keypose while the object settles (success is checked).
        post_success_steps: steps the plan goes on after the first successful one (0: stop there,
            as the protocol's episodes do). A carried object counts as in the basket while the hand
            still lowers it, so a recording that stops there ends on the boundary of the goal: the
            keyframe oracle's replay of it reached the same pose within the executor's 5 mm and
            missed the goal (docs/results.md, "LIBERO keyframe oracle"). Recorded past it, the last
            frames release the object inside the goal; the episode counts as a success only if the
            goal still holds at its end.
        executor: the :class:`LiberoExecutorConfig` that runs the keyposes.
    """

    rim_depth_m: float = 0.015
    top_grasp_depth_m: float = 0.03
    lift_clearance_m: float = 0.08
    release_height_m: float = 0.02
    retreat_m: float = 0.08
    settle_steps: int = 30
    post_success_steps: int = 0
    executor: LiberoExecutorConfig = field(default_factory=LiberoExecutorConfig)


def _yaw_euler(base_R: np.ndarray, yaw_rad: float) -> np.ndarray:
    from pointact.geometry.rotations import matrix_to_euler, yaw_matrix

    return np.asarray(matrix_to_euler(yaw_matrix(np.float64(yaw_rad)) @ base_R), np.float64)


def plan_pick_place(env: LiberoEnv, goal: PickPlaceGoal, cfg: ExpertConfig) -> list[KeyPose]:
    """Keyposes that pick ``goal.obj`` and put it on / in ``goal.target`` from the current state."""
    from pointact.geometry.rotations import axis_angle_to_matrix

    state = env.state().astype(np.float64)
    base_R = np.asarray(axis_angle_to_matrix(state[3:6]), np.float64)
    lo, hi = object_box(env, goal.obj)
    center = (lo + hi) / 2
    size = hi - lo
    category = getattr(_object(env, goal.obj), "category_name", goal.obj)
    if any(c in category for c in RIM_GRASP_CATEGORIES):
        # the wall between the fingers: on the y side nearer the table centre (away from the edge)
        side = -1.0 if center[1] > 0 else 1.0
        grasp = np.array([center[0], center[1] + side * (size[1] / 2 - 0.012), hi[2] - cfg.rim_depth_m])
        yaw = 0.0
    else:
        depth = min(cfg.top_grasp_depth_m, 0.6 * size[2])
        grasp = np.array([center[0], center[1], hi[2] - depth])
        yaw = np.pi / 2 if size[0] < size[1] else 0.0
    euler = _yaw_euler(base_R, yaw)
    grasp_above_bottom = grasp[2] - lo[2]
    offset_xy = grasp[:2] - center[:2]
    target_xy, target_z = target_point(env, goal.target)
    place_z = target_z + cfg.release_height_m + grasp_above_bottom
    carry_z = max(grasp[2] + 0.1, target_z + cfg.lift_clearance_m + grasp_above_bottom)
    place_xy = target_xy + offset_xy
    return [
        KeyPose(grasp, euler, gripper_open=False),                     # approach from above, close
        KeyPose(np.array([*grasp[:2], carry_z]), euler, False),         # lift
        KeyPose(np.array([*place_xy, carry_z]), euler, False),          # carry above the target
        KeyPose(np.array([*place_xy, place_z]), euler, gripper_open=True),  # lower, release
        KeyPose(np.array([*place_xy, place_z + cfg.retreat_m]), euler, True),  # retreat
    ]


@dataclass
class ExpertRollout:
    """One scripted rollout without cameras: ``states`` float64 (T, D) the MuJoCo states before each
    of the ``actions`` float32 (T, 7); ``proprio`` float32 (T, 8); ``failure`` why it stopped short."""

    success: bool
    states: np.ndarray
    actions: np.ndarray
    proprio: np.ndarray
    failure: str = ""

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def run_expert(env: LiberoEnv, goals: list[PickPlaceGoal], cfg: ExpertConfig | None = None) -> ExpertRollout:
    """Run the pick-and-place ``goals`` from the env's current (reset) state, no rendering.

    Stops ``cfg.post_success_steps`` after the first successful step, at a failed keypose
    (:class:`ExecutorError`) or at the env's step limit; the recorded states let a recorder render
    the episode afterwards.
    """
    cfg = cfg or ExpertConfig()
    executor = env.keypoint_executor(cfg.executor)
    states, actions, proprio = [], [], []
    obs = env.observe(render=False)
    failure = ""
    done = False
    steps_after_success: int | None = None  # None until the first successful step

    def act(action: np.ndarray) -> bool:
        nonlocal obs, steps_after_success
        states.append(env.get_state())
        proprio.append(obs["state"])
        actions.append(np.asarray(action, np.float32))
        obs, _, terminated, truncated, info = env.step(action, render=False)
        if steps_after_success is None and info["success"]:
            steps_after_success = 0
        elif steps_after_success is not None:
            steps_after_success += 1
        if steps_after_success is not None and (steps_after_success >= cfg.post_success_steps or truncated):
            return True
        if truncated:
            raise ExecutorError("timeout", "the episode step limit ran out")
        return terminated and steps_after_success is None

    try:
        for goal in goals:
            for key in plan_pick_place(env, goal, cfg):
                executor.start(key, obs["state"])
                releasing = key.gripper_open and not executor.gripper_open
                while True:
                    try:
                        cmd = executor.command(obs["state"])
                    except ExecutorError as err:
                        if not (releasing and err.kind == "unreachable"):
                            raise
                        # the carried object rests on the target short of the planned height
                        # (it slipped in the fingers): release it where the hand stopped
                        executor.start(KeyPose(obs["state"][:3].astype(np.float64), key.euler_xyz, True),
                                       obs["state"])
                        releasing = False
                        continue
                    if cmd is None:
                        break
                    if act(cmd):
                        done = True
                        break
                if done:
                    break
            if done:
                break
        for _ in range(0 if done else cfg.settle_steps):
            if act(executor.hold(obs["state"], executor.gripper_open)):
                done = True
                break
    except ExecutorError as err:
        failure = f"{err.kind}: {err}"
    # a keypose that fails after the first success (the retreat) leaves a success that still holds
    success = (done or steps_after_success is not None) and env.check_success()
    if success:
        failure = ""
    if not actions:
        actions.append(NOOP_ACTION)
        states.append(env.get_state())
        proprio.append(obs["state"])
    return ExpertRollout(success, np.stack(states), np.stack(actions), np.stack(proprio).astype(np.float32), failure)
