"""Layout axis: the scene is arranged differently (LIBERO-Plus: distractor objects added, the
target displaced).

Severity s (0–5), drawn per episode after the env's reset:
  displaced    each of the task's movable objects (free bodies; not those that start inside
               something the task is about, e.g. a peg in its hole) is moved 0.02·s m (s = 5:
               10 cm) across the table in a random direction that keeps it on the table and at
               least 8 cm from the goal and the hand
  distractors  ⌈s/2⌉ physical objects (a cube, a can, a ball: free bodies with mass and contacts)
               stand at random places on the table, 8 cm clear of the goal, the hand, the
               objects and each other
The goal and the success predicate are the task's own. A MuJoCo model cannot gain bodies after
it is compiled, so the adapter rebuilds the env with the distractors in its model (Meta-World:
through the env's public constructor and its scene hook); `wrap` applies this axis first.
An adapter may scale the distance per object (`displacement`), give objects footprints of their
own instead of the fixed clearance (`footprint`, `obstacles`) and add no distractors: LIBERO's
moves the task's objects 0.01·s m and the scene's other objects 0.03·s m, footprint to footprint
(resvla.envs.perturb.adapters.LiberoAdapter says why it adds no bodies).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from resvla.envs.perturb.base import Perturbation

STEP_M = 0.02  # displacement per severity step
CLEARANCE = 0.08  # m between anything placed and what it must not crowd
TRIES = 200


def distractor_count(severity: int) -> int:
    return math.ceil(int(severity) / 2)


class LayoutPerturbation(Perturbation):
    axis = "layout"

    def __init__(self, env, severity, adapter):
        if int(severity) > 0:
            env = adapter.add_distractors(env, distractor_count(severity))
        super().__init__(env, severity, adapter)

    @staticmethod
    def _free(point: np.ndarray, radius: float, taken: list[tuple[np.ndarray, float]], low, high,
              start: np.ndarray | None = None) -> bool:
        """Inside the region and `radius + r` from every (q, r) of `taken`; with `start` (objects with
        footprints of their own) no closer than it already was to what it started nearer than that
        (a bowl at a plate's rim may stay there; the bounding boxes of LIBERO's meshes overlap)."""
        if not (np.all(point >= low) and np.all(point <= high)):
            return False
        for q, r in taken:
            need = radius + r
            if start is not None:
                need = min(need, float(np.linalg.norm(start - q)))
            if np.linalg.norm(point - q) < need:
                return False
        return True

    def on_reset(self, obs, info, rng):
        env, ad = self.env, self.adapter
        model, data = ad.mujoco(env)
        low, high = ad.table_region(env)
        half = CLEARANCE / 2  # two things without footprints of their own keep CLEARANCE apart
        clear = [(p, half if r is None else r) for p, r in ad.obstacles(env)]
        s = self.severity
        moved, placed = {}, {}
        objects = ad.movable_objects(env)
        positions = {name: data.qpos[adr:adr + 2].copy() for name, adr in objects}
        own = {name: ad.footprint(env, name) for name, _ in objects}
        radii = {name: half if r is None else r for name, r in own.items()}
        for name, adr in objects:
            start = positions[name]
            others = [(p, radii[n]) for n, p in positions.items() if n != name]
            distance = ad.displacement(env, name, STEP_M * s)
            for _ in range(TRIES):
                angle = rng.uniform(0, 2 * np.pi)
                new = start + distance * np.array([np.cos(angle), np.sin(angle)])
                if self._free(new, radii[name], clear + others, low, high, None if own[name] is None else start):
                    ad.moved_object(env, start, new)
                    data.qpos[adr:adr + 2] = new
                    positions[name] = new
                    moved[name] = new.round(4).tolist()
                    break
            else:
                moved[name] = None  # nowhere to go at this distance: left where it was
        taken = clear + [(p, radii[n]) for n, p in positions.items()]
        for (name, adr), geom in zip(ad.distractors(env), self._geoms(model)):
            for _ in range(TRIES):
                xy = rng.uniform(low, high)
                if self._free(xy, half, taken, low, high):
                    break
            taken.append((xy, half))
            yaw = rng.uniform(0, 2 * np.pi)
            z = _half_height(model, geom) + 0.001
            data.qpos[adr:adr + 7] = [xy[0], xy[1], z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            dof = model.jnt_dofadr[model.body(name).jntadr[0]]
            data.qvel[dof:dof + 6] = 0.0
            placed[name] = xy.round(4).tolist()
        self.drawn = {"displaced": moved, "distractors": placed}
        return ad.observe(env)

    @staticmethod
    def _geoms(model) -> list[int]:
        from resvla.envs.perturb.adapters import DISTRACTOR_PREFIX

        return [g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name.startswith(DISTRACTOR_PREFIX)]


def _half_height(model, geom: int) -> float:
    kind, size = model.geom_type[geom], model.geom_size[geom]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(size[0])
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(size[0] + size[1])
    return float(size[2] if kind == mujoco.mjtGeom.mjGEOM_BOX else size[1])
