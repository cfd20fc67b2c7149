"""Simulator adapters: the few simulator-specific hooks the perturbations need.

The wrappers (one module per axis) hold the perturbation logic and speak MuJoCo; an adapter
says where things are in one simulator's env: its MuJoCo model and data, the cameras it
renders, which materials are background, the arm's joints, the movable objects, how to
re-observe after a state change. Meta-World's and LIBERO's (`LiberoAdapter`: robosuite on
MuJoCo, `env.sim.model._model`) are below; each simulator names its own (`Simulator.perturb_adapter`),
and `adapter_for` asks the simulator of the env's task.

`Adapter` itself knows no simulator: it serves the axes that need none (language, and sensor
noise on the observation's images) for any gymnasium env that reports its episode seed.

One module (over 500 lines) because it is one interface and its implementations: a hook added to
`Adapter` is implemented for every simulator in the same place, side by side.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from resvla.errors import UserError


class Adapter:
    """Any gymnasium env: the episode seed, and nothing of a simulator's inside."""

    name = "gym"

    def episode_seed(self, env, seed: int | None, info: dict) -> int:
        """The seed that decides the episode: the env's report (`info["seed"]`, which resvla envs give
        even for unseeded resets), else the seed asked for."""
        s = info.get("seed", seed)
        if s is None:
            raise UserError("this env reports no episode seed (info['seed']); reset it with seed= to perturb it")
        return int(s)

    def instruction(self, env) -> str:
        return str(getattr(env, "instruction", ""))

    def task(self, env) -> str:
        return str(getattr(env.unwrapped, "task", ""))

    def _unsupported(self, what: str):
        raise UserError(f"the {what} perturbation needs a simulator adapter; {self.name} envs have none "
                        f"(a simulator names its own: Simulator.perturb_adapter)")

    # --- MuJoCo hooks (simulators with an adapter override these) ----------------------------
    def mujoco(self, env) -> tuple[Any, Any]:
        self._unsupported("model")

    def observe(self, env, state_changed: bool = True) -> dict:
        """A fresh observation of the current simulator state after a state edit (`state_changed`)
        or a model edit that only the cameras can see (camera, light, materials)."""
        self._unsupported("model")

    def cameras(self, env) -> list[str]:
        self._unsupported("camera")

    def background_materials(self, env) -> list[str]:
        self._unsupported("background")

    def render_context(self, env):
        self._unsupported("background")

    def table_height(self, env) -> float:
        """z of the surface the scene stands on: the camera axis pivots where its view meets it
        (0: Meta-World's table top)."""
        return 0.0

    def scene_centre(self, env) -> np.ndarray:
        """The point the light axis turns light positions about (the table's centre)."""
        self._unsupported("light")

    def camera_pivot(self, env) -> np.ndarray | None:
        """The point the camera axis turns and scales the camera about, or None: where its view meets the
        table plane (`table_height`)."""
        return None

    def place_robot(self, env, hand_offset: np.ndarray, joint_offset: np.ndarray) -> dict:
        self._unsupported("robot")

    def arm_dof(self, env) -> int:
        self._unsupported("robot")

    def movable_objects(self, env) -> list[tuple[str, int]]:
        self._unsupported("layout")

    def keep_clear(self, env) -> list[np.ndarray]:
        self._unsupported("layout")

    def table_region(self, env) -> tuple[np.ndarray, np.ndarray]:
        self._unsupported("layout")

    def add_distractors(self, env, count: int):
        self._unsupported("layout")

    def displacement(self, env, body: str, step: float) -> float:
        """How far the layout axis moves this object: `step` (the axis's distance) unless the
        simulator treats some objects differently."""
        return step

    def footprint(self, env, body: str) -> float | None:
        """Half the distance the layout axis keeps between this object and the next (None: the
        axis's fixed clearance)."""
        return None

    def obstacles(self, env) -> list[tuple[np.ndarray, float | None]]:
        """(xy, footprint) of what placed objects keep clear of; by default the `keep_clear` points
        with the axis's fixed clearance."""
        return [(p, None) for p in self.keep_clear(env)]

    def moved_object(self, env, old_xy: np.ndarray, new_xy: np.ndarray) -> None:
        """Tell the simulator an object now starts elsewhere (before the move is written)."""

    def distractors(self, env) -> list[tuple[str, int]]:
        self._unsupported("layout")


# ---- Meta-World ------------------------------------------------------------------------------

_ARM = tuple(f"right_j{i}" for i in range(7))
_GRIPPER = ("r_close", "l_close")
# Background: the floor, the table top and its rim. Not walls of the task (wall_brick), not objects.
_BACKGROUND = ("table_wood", "basic_floor", "wall_metal")
# Objects that start in or on something the task is about: moving them would change the task.
_NOT_DISPLACED = frozenset({"pick-out-of-hole-v3", "peg-unplug-side-v3", "disassemble-v3", "bin-picking-v3",
                            "coffee-pull-v3"})
DISTRACTOR_PREFIX = "resvla_distractor_"
MIN_HAND_Z = 0.10  # m above the table: a start offset never pushes the hand into the objects


class MetaWorldAdapter(Adapter):
    """`resvla.envs.metaworld.env.MetaWorldEnv` (and Meta-World scenes such as mw-lang)."""

    name = "metaworld"

    @staticmethod
    def _base(env):
        base = env.unwrapped
        if not hasattr(base, "unwrapped_metaworld"):
            raise UserError(f"not a Meta-World env: {type(base).__name__}")
        return base

    def mujoco(self, env):
        mw = self._base(env).unwrapped_metaworld
        return mw.model, mw.data

    def observe(self, env, state_changed: bool = True) -> dict:
        base = self._base(env)
        return base.refresh_observation()  # Meta-World's own refresh serves both cases

    def cameras(self, env) -> list[str]:
        camera = self._base(env).camera
        return [] if camera is None else [camera]

    def background_materials(self, env) -> list[str]:
        model, _ = self.mujoco(env)
        names = {model.material(i).name for i in range(model.nmat)}
        return [m for m in _BACKGROUND if m in names]

    def render_context(self, env):
        return self._base(env).render_context

    def scene_centre(self, env) -> np.ndarray:
        return np.array([0.0, 0.6, 0.0])  # the table's centre

    def arm_dof(self, env) -> int:
        return len(_ARM)

    def place_robot(self, env, hand_offset: np.ndarray, joint_offset: np.ndarray) -> dict:
        """Offset the arm's joints, then drive the hand (mocap-welded in Meta-World) to its start
        position + `hand_offset` as Meta-World's own `_reset_hand` does (50 settling steps, gripper
        open). The weld pulls the hand to the target; the joint offset survives in the arm's
        redundant posture. Returns where the hand ended up."""
        import mujoco

        mw = self._base(env).unwrapped_metaworld
        model, data = mw.model, mw.data
        adr = [model.joint(j).qposadr[0] for j in _ARM]
        lo, hi = model.jnt_range[[model.joint(j).id for j in _ARM]].T
        data.qpos[adr] = np.clip(data.qpos[adr] + joint_offset, lo, hi)
        data.qvel[[model.joint(j).dofadr[0] for j in _ARM]] = 0.0
        mujoco.mj_forward(model, data)
        start = np.asarray(mw.hand_init_pos, dtype=np.float64)
        target = np.clip(start + hand_offset, mw.mocap_low, mw.mocap_high)
        target[2] = max(target[2], min(start[2], MIN_HAND_Z))  # not down into the objects on the table
        mocap = model.body_mocapid[model.body("mocap").id]
        for _ in range(50):
            data.mocap_pos[mocap][:] = target
            data.mocap_quat[mocap][:] = np.array([1.0, 0.0, 1.0, 0.0])
            mw.do_simulation([-1, 1], mw.frame_skip)
        mw.init_tcp = mw.tcp_center  # as _reset_hand: reward shaping measures from here
        return {"hand_target": target.round(4).tolist(), "tcp": np.asarray(mw.tcp_center).round(4).tolist()}

    def movable_objects(self, env) -> list[tuple[str, int]]:
        """(body name, qpos address) of the task's free-jointed objects that may be displaced."""
        base = self._base(env)
        task = base.scene.base_task if base.scene is not None else base.task
        if task in _NOT_DISPLACED:
            return []
        model, _ = self.mujoco(env)
        out = []
        for j in range(model.njnt):
            body = model.body(model.jnt_bodyid[j]).name
            if model.jnt_type[j] == 0 and not body.startswith(DISTRACTOR_PREFIX):
                out.append((body, int(model.jnt_qposadr[j])))
        return out

    def keep_clear(self, env) -> list[np.ndarray]:
        """xy points that displaced objects and distractors keep away from: the goal(s), the hand."""
        mw = self._base(env).unwrapped_metaworld
        points = [np.asarray(mw._target_pos, dtype=np.float64)[:2], np.asarray(mw.tcp_center)[:2]]
        model, data = mw.model, mw.data
        for i in range(model.nsite):  # mw-lang's candidate goals
            if model.site(i).name.startswith("resvla_goal_"):
                points.append(np.asarray(data.site_xpos[i])[:2].copy())
        return points

    def table_region(self, env) -> tuple[np.ndarray, np.ndarray]:
        return np.array([-0.35, 0.45]), np.array([0.35, 0.88])

    def add_distractors(self, env, count: int):
        """The same env rebuilt with `count` physical distractor objects (free bodies, parked off the
        table until the layout wrapper places them). A MuJoCo model cannot gain bodies once compiled,
        so this builds a new MetaWorldEnv through its public constructor and scene hook and closes
        the old one."""
        from resvla.envs.metaworld.env import MetaWorldEnv

        base = self._base(env)
        if env is not base:
            raise UserError("the layout perturbation must wrap the Meta-World env itself (it is applied first)")
        scene = DistractorScene(base.scene, base.task, count)
        new = MetaWorldEnv(base.task, base.settings, scene=scene)
        base.close()
        return new

    def moved_object(self, env, old_xy, new_xy) -> None:
        # The task's start position of its object (reward shaping measures from it; success does not).
        mw = self._base(env).unwrapped_metaworld
        init = np.asarray(mw.obj_init_pos, dtype=np.float64)
        if init.shape[0] >= 2 and np.allclose(init[:2], old_xy, atol=2e-3):
            init = init.copy()
            init[:2] = new_xy
            mw.obj_init_pos = init

    def distractors(self, env) -> list[tuple[str, int]]:
        model, _ = self.mujoco(env)
        return [(model.body(model.jnt_bodyid[j]).name, int(model.jnt_qposadr[j])) for j in range(model.njnt)
                if model.body(model.jnt_bodyid[j]).name.startswith(DISTRACTOR_PREFIX)]


def _distractor_shapes(count: int) -> list[dict]:
    """Fixed looks (the model is built once per env; where they go is drawn per episode)."""
    import mujoco

    shapes = [
        (mujoco.mjtGeom.mjGEOM_BOX, [0.025, 0.025, 0.025], (0.95, 0.55, 0.10, 1.0)),  # orange cube
        (mujoco.mjtGeom.mjGEOM_CYLINDER, [0.03, 0.04, 0.0], (0.15, 0.55, 0.95, 1.0)),  # blue can
        (mujoco.mjtGeom.mjGEOM_SPHERE, [0.03, 0.0, 0.0], (0.20, 0.75, 0.30, 1.0)),  # green ball
        (mujoco.mjtGeom.mjGEOM_BOX, [0.04, 0.015, 0.02], (0.85, 0.85, 0.20, 1.0)),  # yellow bar
        (mujoco.mjtGeom.mjGEOM_CAPSULE, [0.02, 0.03, 0.0], (0.70, 0.30, 0.80, 1.0)),  # purple capsule
    ]
    return [{"type": t, "size": s, "rgba": c} for t, s, c in (shapes * 2)[:count]]


class DistractorScene:
    """A Meta-World `Scene` that is another (or the plain task) plus distractor bodies.

    Duck-typed on `resvla.envs.metaworld.env.Scene` (edit_model, setup, wrap_expert, after_reset, instruction,
    exported_state, hides_goal, base_task); everything but `edit_model` goes to the inner scene,
    or to the plain task's behaviour."""

    def __init__(self, inner, task: str, count: int):
        self.inner, self.task, self.count = inner, task, int(count)
        self.base_task = inner.base_task if inner is not None else task
        self.hides_goal = bool(inner.hides_goal) if inner is not None else False
        self.shapes = _distractor_shapes(self.count)

    def edit_model(self, spec) -> None:
        if self.inner is not None:
            self.inner.edit_model(spec)
        # Bodies go last in the world body, so their joints come after every Meta-World qpos index.
        for i, shape in enumerate(self.shapes):
            body = spec.worldbody.add_body(name=f"{DISTRACTOR_PREFIX}{i}", pos=[1.5 + 0.2 * i, 0.0, 0.1])
            body.add_freejoint(name=f"{DISTRACTOR_PREFIX}joint{i}")
            # Meta-World's models take inertia from geom groups 4–5 only: give the body its own.
            body.explicitinertial = True
            body.mass, body.inertia = 0.05, [2e-5, 2e-5, 2e-5]
            body.add_geom(type=shape["type"], size=shape["size"], rgba=list(shape["rgba"]), condim=3,
                          friction=[1.0, 0.005, 0.0001])

    def setup(self, env) -> None:
        if self.inner is not None:
            self.inner.setup(env)

    def wrap_expert(self, expert):
        return self.inner.wrap_expert(expert) if self.inner is not None else expert

    def after_reset(self, env, rng) -> None:
        if self.inner is not None:
            self.inner.after_reset(env, rng)

    def instruction(self, paraphrase_rng) -> str:
        if self.inner is not None:
            return self.inner.instruction(paraphrase_rng)
        from resvla.envs.metaworld.instructions import instruction_for

        return instruction_for(self.task, paraphrase_rng)

    def exported_state(self, env, raw):
        return self.inner.exported_state(env, raw) if self.inner is not None else raw


class LiberoAdapter(Adapter):
    """`resvla.envs.libero.env.LiberoEnv` (robosuite 1.4 on MuJoCo), under any wrappers (SeededScenes).

    robosuite's hard reset (LiberoEnv's default) builds a new MjModel, MjData and render context at
    every reset from the same XML, so every hook looks them up afresh (the wrappers' saved base
    values, taken from the first model, are those of every later one), and edits made after the
    reset land in the episode's own model. The perturbations act after LiberoEnv's reset, i.e. after
    the official initial state is set and the protocol's 10 wait steps have let the objects settle;
    the step counter, the init-state index and the seed are untouched. Where each axis acts:

      camera      `agentview` (fixed in the world; the wrist camera rides on the hand and is left)
      light       the arena's lights and the headlight
      background  the materials of the arena's geoms: floor, walls, table top and legs (not the
                  robot, the objects or the fixtures)
      robot       the 7 Panda joints (LIBERO-Plus: joints only; the hand offset is not used), set in
                  the sim, the OSC controller's nullspace posture and goal moved with them
      layout      the scene's own objects rearranged (see `movable_objects`); no bodies are added
    """

    name = "libero"
    ARM_DOF = 7
    TARGET_SCALE, OTHER_SCALE = 0.5, 1.5  # × the layout axis's displacement (0.02 m per severity step)
    GAP = 0.01  # m left between two footprints when the layout axis places an object

    @staticmethod
    def _base(env):
        base = env.unwrapped
        if not hasattr(base, "libero_env") or base.libero_env is None:
            raise UserError(f"not an open LIBERO env: {type(base).__name__}")
        return base

    def _robosuite(self, env):
        return self._base(env).libero_env.env

    def task(self, env) -> str:
        return self._base(env).task.id  # the name `resvla eval` reports and instructions.json is keyed by

    def mujoco(self, env):
        sim = self._robosuite(env).sim
        return sim.model._model, sim.data._data

    def observe(self, env, state_changed: bool = True) -> dict:
        """LiberoEnv's observation after an edit (its cameras re-rendered). After a state edit
        (robot, layout): mj_forward, then robosuite's observables recomputed (forced: no step in
        between) as the raw observation LiberoEnv builds from (it has no public refresh).
        After a model edit only the cameras see (camera, light, background): mj_camlight alone, which
        places cameras and lights from the bodies' current poses. A full mj_forward there would
        move every body to the post-step qpos (robosuite observes the pre-integration kinematics of
        the last step, ≈ 1e-4 apart) and change the next steps' solver warm start: measured, the
        state then differs from the unperturbed episode's by 1.5e-4."""
        import mujoco

        base = self._base(env)
        model, data = self.mujoco(env)
        if state_changed:
            mujoco.mj_forward(model, data)
            base._raw = self._robosuite(env)._get_observations(force_update=True)
        else:
            mujoco.mj_camlight(model, data)
        return base._observation()

    def cameras(self, env) -> list[str]:
        return ["agentview"]

    def _arena_bodies(self, env) -> set[int]:
        """Root bodies of the arena (world, table, floor): not the robot, mount, objects or fixtures."""
        rs = self._robosuite(env)
        model, _ = self.mujoco(env)
        scene = {o.root_body for o in (*rs.objects_dict.values(), *rs.fixtures_dict.values())}
        roots = {int(r) for r in model.body_rootid}
        return {r for r in roots if model.body(r).name not in scene
                and not model.body(r).name.startswith(("robot0_", "gripper0_", "mount0_"))}

    def background_materials(self, env) -> list[str]:
        model, _ = self.mujoco(env)
        arena = self._arena_bodies(env)
        mats = {int(model.geom_matid[g]) for g in range(model.ngeom)
                if int(model.body_rootid[model.geom_bodyid[g]]) in arena and model.geom_matid[g] >= 0}
        return [model.material(m).name for m in sorted(mats)]

    def render_context(self, env):
        """The offscreen renderer's MjrContext (made current: textures are uploaded to it), or None
        when the env renders nothing (cameras=None) or has not yet made one."""
        ctx = getattr(self._robosuite(env).sim, "_render_context_offscreen", None)
        if ctx is None:
            return None
        ctx.gl_ctx.make_current()
        return ctx.con

    def _table(self, env) -> tuple[np.ndarray, np.ndarray | None]:
        """(centre of the top surface, half sizes in xy or None): the arena's table, or the floor
        (libero_object's EmptyArena) at z = 0."""
        arena = self._robosuite(env).model.mujoco_arena
        size, offset = getattr(arena, "table_full_size", None), getattr(arena, "table_offset", None)
        if size is None or offset is None:
            return np.zeros(3), None
        return np.asarray(offset, dtype=np.float64), np.asarray(size, dtype=np.float64)[:2] / 2

    def table_height(self, env) -> float:
        return float(self._table(env)[0][2])

    def camera_pivot(self, env) -> np.ndarray:
        # LIBERO-Plus's (envs/problems/libero_tabletop_manipulation.py, scale_distance_from_pivot and
        # rotate_around_y: `pivot_point = axis_point = [0, 0, 0.8]`; rotate_around_z turns about the world z axis)
        return np.array([0.0, 0.0, 0.8])

    def scene_centre(self, env) -> np.ndarray:
        return self._table(env)[0].copy()

    def arm_dof(self, env) -> int:
        return self.ARM_DOF

    def place_robot(self, env, hand_offset: np.ndarray, joint_offset: np.ndarray) -> dict:
        """Start joints = the episode's start joints + `joint_offset` (LIBERO-Plus: default + 0.1 ×
        a random unit direction), clipped to the joint ranges, at rest; the OSC controller takes
        them as its nullspace posture and holds the hand where it now is (as robosuite's own reset
        does for `init_qpos`). `hand_offset` is not used: LIBERO-Plus perturbs the joints only."""
        import mujoco

        rs = self._robosuite(env)
        robot = rs.robots[0]
        model, data = self.mujoco(env)
        qadr, vadr = list(robot._ref_joint_pos_indexes), list(robot._ref_joint_vel_indexes)
        lo, hi = model.jnt_range[list(robot._ref_joint_indexes)].T
        start = data.qpos[qadr].copy()
        data.qpos[qadr] = np.clip(start + joint_offset, lo, hi)
        data.qvel[vadr] = 0.0
        mujoco.mj_forward(model, data)
        robot.controller.update(force=True)
        robot.controller.update_initial_joints(data.qpos[qadr].copy())  # also resets the OSC goal
        eef = data.site_xpos[model.site(robot.controller.eef_name).id].copy()
        return {"hand_offset": None, "start_joints": start.round(4).tolist(),
                "joints": data.qpos[qadr].round(4).tolist(), "eef": eef.round(4).tolist()}

    # --- layout ----------------------------------------------------------------------------------
    # A compiled MjModel cannot gain bodies, and robosuite builds LIBERO's model from the task's BDDL
    # file: adding distractors means writing a new BDDL file with extra objects (as LIBERO-Plus does,
    # from its object library) AND new initial states, since the official 50 are flat qpos vectors
    # of the original model (one more free joint and `set_init_state` no longer fits). So the layout
    # axis does not add bodies here: the scene's own non-target objects (LIBERO scenes have 2-6 of
    # them) are the distractors and are moved further, the task's objects a little. The success
    # predicate (the BDDL goal, evaluated on the current poses) and the init states are untouched.

    def _targets(self, env) -> set[str]:
        """The objects the task is about: BDDL obj_of_interest and every name in the goal state."""
        rs = self._robosuite(env)
        names = set(getattr(rs, "obj_of_interest", []) or [])

        def walk(x):
            if isinstance(x, str):
                names.add(x)
            elif isinstance(x, (list, tuple)):
                for y in x:
                    walk(y)
        walk(rs.parsed_problem.get("goal_state", []))
        return names & set(rs.objects_dict)

    def _object_geoms(self, env, name: str) -> list[int]:
        rs = self._robosuite(env)
        model, _ = self.mujoco(env)
        root = model.body(rs.objects_dict.get(name, rs.fixtures_dict.get(name)).root_body).id
        return [g for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] == root]

    def _resting(self, env) -> list[str]:
        """Free objects that touch the arena (table or floor) and nothing else but the arena: moving
        them in xy keeps them standing. Objects on or in something (a plate, a cabinet, a basket), or
        leaning on a neighbour, stay."""
        rs = self._robosuite(env)
        model, data = self.mujoco(env)
        arena = self._arena_bodies(env)
        owner = {g: n for n in rs.objects_dict for g in self._object_geoms(env, n)}
        on_arena, on_other = set(), set()
        for i in range(data.ncon):
            a, b = int(data.contact[i].geom1), int(data.contact[i].geom2)
            for g, h in ((a, b), (b, a)):
                if g in owner:
                    (on_arena if int(model.body_rootid[model.geom_bodyid[h]]) in arena else on_other).add(owner[g])
        free = {n for n in rs.objects_dict
                if any(model.jnt_type[j] == 0 for j in range(model.njnt)
                       if model.body_rootid[model.jnt_bodyid[j]] == model.body(rs.objects_dict[n].root_body).id)}
        return [n for n in rs.objects_dict if n in free and n in on_arena and n not in on_other]

    def movable_objects(self, env) -> list[tuple[str, int]]:
        """(root body, qpos address) of the resting free objects, the task's objects first."""
        rs = self._robosuite(env)
        model, _ = self.mujoco(env)
        targets = self._targets(env)
        out = []
        for name in sorted(self._resting(env), key=lambda n: n not in targets):
            body = model.body(rs.objects_dict[name].root_body)
            out.append((body.name, int(model.jnt_qposadr[body.jntadr[0]])))
        return out

    def _name_of(self, env, body: str) -> str:
        rs = self._robosuite(env)
        return next(n for n, o in (*rs.objects_dict.items(), *rs.fixtures_dict.items()) if o.root_body == body)

    def displacement(self, env, body: str, step: float) -> float:
        """The task's objects move `TARGET_SCALE` × the axis's distance, the others `OTHER_SCALE` ×."""
        return step * (self.TARGET_SCALE if self._name_of(env, body) in self._targets(env) else self.OTHER_SCALE)

    def footprint(self, env, body: str) -> float:
        """Radius in xy of the object's geoms' bounding boxes about its body position, + half the gap."""
        model, data = self.mujoco(env)
        bid = model.body(body).id
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        radius = 0.0
        for g in self._object_geoms(env, self._name_of(env, body)):
            centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            corners = (centre + signs * half) @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            radius = max(radius, float(np.linalg.norm(corners[:, :2] - data.xpos[bid][:2], axis=1).max()))
        return radius + self.GAP / 2

    def obstacles(self, env) -> list[tuple[np.ndarray, float]]:
        """What placed objects keep clear of: the fixtures (cabinets, stoves, racks) and the objects
        that do not move (on or in something), each as (xy, footprint). The hand starts well above
        the table (≥ 20 cm in every suite), so it is no obstacle."""
        rs = self._robosuite(env)
        model, data = self.mujoco(env)
        moving = {b for b, _ in self.movable_objects(env)}
        out = []
        for obj in (*rs.fixtures_dict.values(), *rs.objects_dict.values()):
            if obj.root_body not in moving:
                out.append((data.xpos[model.body(obj.root_body).id][:2].copy(), self.footprint(env, obj.root_body)))
        return out

    def keep_clear(self, env) -> list[np.ndarray]:
        return [xy for xy, _ in self.obstacles(env)]

    def table_region(self, env) -> tuple[np.ndarray, np.ndarray]:
        """Where objects may be put: the box around the scene's objects (the task's placement
        regions, within the arm's reach) grown by 5 cm, inside the table top less 5 cm."""
        rs = self._robosuite(env)
        model, data = self.mujoco(env)
        xy = np.array([data.xpos[model.body(o.root_body).id][:2] for o in rs.objects_dict.values()])
        low, high = xy.min(0) - 0.05, xy.max(0) + 0.05
        centre, half = self._table(env)
        if half is not None:
            low, high = np.maximum(low, centre[:2] - half + 0.05), np.minimum(high, centre[:2] + half - 0.05)
        return low, high

    def add_distractors(self, env, count: int):
        return env  # no bodies are added (see above): the scene's non-target objects serve

    def distractors(self, env) -> list[tuple[str, int]]:
        return []


def adapter_for(env, adapter: Adapter | None = None) -> Adapter:
    """`adapter`, or (None) the one named by the simulator whose row the env names (`env.simulator`,
    `Simulator.perturb_adapter`); an env that names none (any gymnasium env) gets the generic `Adapter`."""
    if adapter is not None:
        return adapter
    name = getattr(env.unwrapped, "simulator", None)
    if name is None:
        return Adapter()
    from resvla.envs import SIMULATORS  # here: resvla.envs imports the perturbations

    row = next((r for r in SIMULATORS if r.name == name), None)
    if row is None:
        raise UserError(f"the env names simulator {name!r}, which has no row in resvla.envs.SIMULATORS")
    found = row.load().perturb_adapter()
    if found is None:
        raise UserError(f"{name} envs take no perturbations (its simulator names no adapter)")
    return found
