"""Background axis: the table, its rim and the floor get other colours and textures.

Severity s (0–5), drawn per episode for each background material (Meta-World: table_wood,
wall_metal (the table's rim), basic_floor; the adapter names them):
  colour   the material's RGBA (which multiplies its texture) moves 0.15·s of the way from
           white to a random colour
  texture  its texture image is blended with a procedural pattern (checker, stripes, speckle,
           marble or a flat colour, drawn per material) at weight 0.2·s: s = 5 replaces it
Edits `model.mat_rgba` and `model.tex_data` of those materials only (objects and the robot keep
theirs), and re-uploads the edited textures to the env's render context.
"""

from __future__ import annotations

import mujoco
import numpy as np

from resvla.envs.perturb.base import Perturbation

TINT, TEXTURE = 0.15, 0.2  # per severity step
PATTERNS = ("checker", "stripes", "speckle", "marble", "flat")
_RGB = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)


def pattern(kind: str, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A (h, w, 3) float image in [0, 1]: two random colours laid out as `kind`."""
    step = max(1, min(h, w) // 128)  # drawn at ≤ 128 px, then repeated up
    sh, sw = -(-h // step), -(-w // step)
    a, b = rng.uniform(0.05, 0.95, 3), rng.uniform(0.05, 0.95, 3)
    yy, xx = np.mgrid[0:sh, 0:sw].astype(np.float64)
    if kind == "checker":
        cell = rng.integers(6, 24)
        mix = ((yy // cell + xx // cell) % 2)
    elif kind == "stripes":
        theta, period = rng.uniform(0, np.pi), rng.uniform(6, 30)
        mix = (np.sin((xx * np.cos(theta) + yy * np.sin(theta)) * 2 * np.pi / period) > 0).astype(np.float64)
    elif kind == "speckle":
        coarse = rng.uniform(0, 1, (sh // 8 + 1, sw // 8 + 1))
        mix = np.kron(coarse, np.ones((8, 8)))[:sh, :sw] * 0.7 + 0.3 * rng.uniform(0, 1, (sh, sw))
    elif kind == "marble":
        f1, f2, ph = rng.uniform(0.02, 0.08), rng.uniform(0.02, 0.08), rng.uniform(0, 2 * np.pi)
        mix = 0.5 + 0.5 * np.sin(xx * f1 + 3 * np.sin(yy * f2 + ph))
    else:  # flat
        mix = np.zeros((sh, sw))
    img = a * (1 - mix[..., None]) + b * mix[..., None]
    return np.repeat(np.repeat(img, step, 0), step, 1)[:h, :w]


class BackgroundPerturbation(Perturbation):
    axis = "background"

    def __init__(self, env, severity, adapter):
        super().__init__(env, severity, adapter)
        if self.severity:
            model, _ = adapter.mujoco(env)
            self.materials = [model.material(n).id for n in adapter.background_materials(env)]
            self.base_rgba = model.mat_rgba[self.materials].copy()
            self.textures = sorted({int(model.mat_texid[m, _RGB]) for m in self.materials} - {-1})
            self.base_tex = {t: self._tex(model, t).copy() for t in self.textures}

    @staticmethod
    def _tex(model, t: int) -> np.ndarray:
        adr, h, w, c = model.tex_adr[t], model.tex_height[t], model.tex_width[t], model.tex_nchannel[t]
        return model.tex_data[adr:adr + h * w * c].reshape(h, w, c)

    def before_reset(self) -> None:
        model, _ = self.adapter.mujoco(self.env)
        model.mat_rgba[self.materials] = self.base_rgba
        for t, data in self.base_tex.items():
            self._tex(model, t)[:] = data

    def _upload(self, model) -> None:
        ctx = self.adapter.render_context(self.env)
        if ctx is not None:  # a context made later uploads the model's (edited) textures itself
            for t in self.textures:
                mujoco.mjr_uploadTexture(model, ctx, t)

    def restore(self) -> None:
        self.before_reset()
        self._upload(self.adapter.mujoco(self.env)[0])

    def on_reset(self, obs, info, rng):
        model, _ = self.adapter.mujoco(self.env)
        s = self.severity
        drawn = {}
        for k, m in enumerate(self.materials):
            colour = rng.uniform(0.05, 1.0, 3)
            rgba = self.base_rgba[k].copy()
            rgba[:3] = (1 - TINT * s) * rgba[:3] + TINT * s * colour
            model.mat_rgba[m] = rgba
            drawn[model.material(m).name] = {"rgba": rgba.round(3).tolist()}
        for t in self.textures:
            base = self.base_tex[t]
            kind = PATTERNS[int(rng.integers(len(PATTERNS)))]
            img = pattern(kind, base.shape[0], base.shape[1], rng)
            weight = min(1.0, TEXTURE * s)
            mixed = (1 - weight) * base[..., :3] / 255.0 + weight * img
            self._tex(model, t)[..., :3] = np.clip(mixed * 255.0 + 0.5, 0, 255).astype(np.uint8)
            drawn[model.texture(t).name or f"texture{t}"] = {"pattern": kind}
        self._upload(model)
        self.drawn = drawn
        return self.adapter.observe(self.env, state_changed=False)

    def close(self):
        # Leave the model as built (an env closed and reopened elsewhere sees no leftovers).
        if self.severity:
            self.before_reset()
        super().close()
