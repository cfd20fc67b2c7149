"""Camera axis: the viewpoint moves, as a camera bumped on its mount would.

Severity s (0–5) of the camera the policy looks through (LIBERO-Plus: the agent-view camera):
  yaw     rotation about the world z axis through the pivot, ±5°·s
  pitch   rotation about the camera's horizontal axis through the pivot (elevation), ±3°·s
  dolly   distance to the pivot × (1 ± 0.05·s)
each of size s·step × U(0.75, 1) and random side, drawn per episode. The pivot is where the
optical axis meets the table plane (the adapter's `table_height`: Meta-World z = 0, LIBERO the
table top or the floor), so the scene stays in view; only `cam_pos` and
`cam_quat` of that camera change. Cameras riding on the robot (Meta-World's gripperPOV,
behindGripper) do not move with their mount being bumped: asking for them is a UserError.
"""

from __future__ import annotations

import mujoco
import numpy as np

from resvla.envs.perturb.base import Perturbation, signed
from resvla.errors import UserError

YAW_DEG, PITCH_DEG, DOLLY = 5.0, 3.0, 0.05  # per severity step
TABLE_Z = 0.0


def _quat(axis: np.ndarray, angle: float) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, dtype=np.float64), float(angle))
    return q


def _mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, a, b)
    return q


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, dtype=np.float64), q)
    return out


def pivot_of(pos: np.ndarray, quat: np.ndarray, plane_z: float = TABLE_Z) -> np.ndarray:
    """Where the camera's optical axis (its −z) meets the plane z = plane_z (1 m ahead if never)."""
    forward = _rotate(quat, np.array([0.0, 0.0, -1.0]))
    if forward[2] < -1e-6:
        t = (plane_z - pos[2]) / forward[2]
        if 0 < t < 10:
            return pos + t * forward
    return pos + forward


def moved_pose(pos: np.ndarray, quat: np.ndarray, yaw: float, pitch: float, scale: float,
               plane_z: float = TABLE_Z) -> tuple[np.ndarray, np.ndarray]:
    """(pos, quat) after yawing by `yaw` and pitching by `pitch` (radians) about the pivot (on the
    plane z = plane_z) and moving to `scale` × the distance from it."""
    pivot = pivot_of(pos, quat, plane_z)
    right = _rotate(quat, np.array([1.0, 0.0, 0.0]))
    q = _mul(_quat(np.array([0.0, 0.0, 1.0]), yaw), _quat(right, pitch))
    new_pos = pivot + scale * _rotate(q, pos - pivot)
    new_quat = _mul(q, quat)
    return new_pos, new_quat / np.linalg.norm(new_quat)


class CameraPerturbation(Perturbation):
    axis = "camera"

    def __init__(self, env, severity, adapter):
        super().__init__(env, severity, adapter)
        self.ids: list[int] = []
        if self.severity:
            model, _ = adapter.mujoco(env)
            for name in adapter.cameras(env):
                cid = model.camera(name).id
                if model.cam_bodyid[cid] != 0 or model.cam_mode[cid] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
                    raise UserError(f"the camera perturbation moves cameras fixed in the world; {name!r} rides on "
                                    f"body {model.body(model.cam_bodyid[cid]).name!r}")
                self.ids.append(cid)
            self.base_pos = model.cam_pos[self.ids].copy()
            self.base_quat = model.cam_quat[self.ids].copy()

    def before_reset(self) -> None:
        model, _ = self.adapter.mujoco(self.env)
        model.cam_pos[self.ids] = self.base_pos
        model.cam_quat[self.ids] = self.base_quat

    def on_reset(self, obs, info, rng):
        if not self.ids:
            return obs
        model, _ = self.adapter.mujoco(self.env)
        s = self.severity
        yaw = signed(rng, YAW_DEG * s)
        pitch = signed(rng, PITCH_DEG * s)
        scale = 1.0 + signed(rng, DOLLY * s)
        plane = self.adapter.table_height(self.env)
        for k, cid in enumerate(self.ids):
            pos, quat = moved_pose(self.base_pos[k], self.base_quat[k], np.deg2rad(yaw), np.deg2rad(pitch), scale,
                                   plane)
            model.cam_pos[cid], model.cam_quat[cid] = pos, quat
        self.drawn = {"yaw_deg": round(yaw, 3), "pitch_deg": round(pitch, 3), "distance_scale": round(scale, 4)}
        return self.adapter.observe(self.env, state_changed=False)  # the camera moved, then a fresh frame
