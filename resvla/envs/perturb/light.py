"""Light axis: the room's lighting changes (LIBERO-Plus: direction, intensity, colour).

Severity s (0–5), drawn per episode, applied to the MuJoCo model's lights and headlight:
  intensity  every light's diffuse, specular and ambient × 2^(±0.3·s) (one factor for the scene:
             s = 5 is ×2.8 brighter or ×0.35 darker)
  colour     the same lights tinted by 1 + 0.08·s·u (u a random unit RGB direction, the tint
             normalised to mean 1: hue changes, brightness does not)
  direction  each model light's direction (and position, about the table centre: the adapter's
             `scene_centre`) turned by
             10°·s about a random axis, kept pointing downward
Only `model.light_*` and `model.vis.headlight` change. Shadows are not varied: the env renders
without a shadow map for speed (resvla.envs.renderer.fast_rendering).
"""

from __future__ import annotations

import mujoco
import numpy as np

from resvla.envs.perturb.base import Perturbation, signed, unit_vector

INTENSITY_LOG2, TINT, TURN_DEG = 0.3, 0.08, 10.0  # per severity step


def _turn(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    q, out = np.zeros(4), np.zeros(3)
    mujoco.mju_axisAngle2Quat(q, axis, angle)
    mujoco.mju_rotVecQuat(out, np.asarray(v, dtype=np.float64), q)
    return out


class LightPerturbation(Perturbation):
    axis = "light"

    def __init__(self, env, severity, adapter):
        super().__init__(env, severity, adapter)
        if self.severity:
            model, _ = adapter.mujoco(env)
            self.base = {k: getattr(model, k).copy() for k in
                         ("light_diffuse", "light_ambient", "light_specular", "light_dir", "light_pos")}
            h = model.vis.headlight
            self.base_head = (h.ambient.copy(), h.diffuse.copy(), h.specular.copy())

    def before_reset(self) -> None:
        model, _ = self.adapter.mujoco(self.env)
        for k, v in self.base.items():
            getattr(model, k)[:] = v
        h = model.vis.headlight
        h.ambient[:], h.diffuse[:], h.specular[:] = self.base_head

    def on_reset(self, obs, info, rng):
        model, _ = self.adapter.mujoco(self.env)
        s = self.severity
        factor = 2.0 ** signed(rng, INTENSITY_LOG2 * s)
        tint = 1.0 + TINT * s * unit_vector(rng, 3)
        tint = tint / tint.mean()
        gain = np.clip(factor * tint, 0.0, None)
        for k in ("light_diffuse", "light_ambient", "light_specular"):
            getattr(model, k)[:] = np.clip(self.base[k] * gain, 0.0, 1.5)
        h = model.vis.headlight
        h.ambient[:] = np.clip(self.base_head[0] * gain, 0.0, 1.5)
        h.diffuse[:] = np.clip(self.base_head[1] * gain, 0.0, 1.5)
        h.specular[:] = np.clip(self.base_head[2] * gain, 0.0, 1.5)
        turns = []
        centre = self.adapter.scene_centre(self.env)
        for i in range(model.nlight):
            angle = np.deg2rad(TURN_DEG * s * rng.uniform(0.75, 1.0))
            axis = unit_vector(rng, 3)
            d = _turn(self.base["light_dir"][i], axis, angle)
            if d[2] > -0.2:  # keep it shining down onto the scene
                d[2] = -0.2
            model.light_dir[i] = d / np.linalg.norm(d)
            model.light_pos[i] = centre + _turn(self.base["light_pos"][i] - centre, axis, angle)
            turns.append(round(float(np.rad2deg(angle)), 2))
        self.drawn = {"intensity": round(float(factor), 4), "tint": tint.round(4).tolist(), "turn_deg": turns}
        return self.adapter.observe(self.env, state_changed=False)
