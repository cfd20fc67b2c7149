"""Sensor-noise axis: the camera's image degrades (LIBERO-Plus: motion, Gaussian, zoom and glass
blur, fog; severity 1–10). The scene is untouched: this acts on the rendered frame only.

Per episode one kind is drawn (or fixed with `kind=`); severity s (0–10), lengths in pixels of a
128-px frame (scaled with the frame's size):
  gaussian  additive noise, σ = 0.015·s of full scale, fresh every frame
  motion    blur along a line of 1 + 1.2·s px at a per-episode angle (a shaking mount)
  zoom      the mean of the frame zoomed by 1 … 1 + 0.03·s about its centre (6 steps)
  glass     a frosted pane: blurred with σ = 0.4 + 0.1·s, pixels displaced by up to 1 + s/3 px
            (a field fixed per episode), blurred again
  fog       blended towards a smooth bright haze field, weight 0.05·s (s = 10: half haze)
Every `observation.images.*` entry is degraded, at reset and at every step; nothing else changes.
A step the env does not render (`step(action, render=False)`) still draws what its frames would
have drawn (the Gaussian noise, < 1 ms at 96 px), so every rendered frame gets the noise it
gets when every step renders: an episode is the same whichever frames are skipped.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from resvla.envs.perturb.base import Perturbation
from resvla.envs.protocol import IMAGE_PREFIX

KINDS = ("gaussian", "motion", "zoom", "glass", "fog")
REFERENCE = 128  # px: the scales above are for a frame this wide


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    n = max(1, int(round(length)))
    size = n if n % 2 else n + 1
    k = np.zeros((size, size))
    c = size // 2
    for t in np.linspace(-(n - 1) / 2, (n - 1) / 2, n * 4):
        k[int(round(c + t * np.sin(angle))), int(round(c + t * np.cos(angle)))] += 1
    return k / k.sum()


def _smooth_field(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth field in [0, 1]: octaves of coarse noise, each upsampled (like ImageNet-C's plasma fog)."""
    field = np.zeros((h, w))
    for octave, weight in ((4, 1.0), (8, 0.5), (16, 0.25)):
        coarse = rng.uniform(0, 1, (octave, octave))
        field += weight * ndimage.zoom(coarse, (h / octave, w / octave), order=1)[:h, :w]
    field -= field.min()
    return field / max(field.max(), 1e-9)


class Degrader:
    """One episode's degradation of frames of one size (state: the kind's per-episode draws)."""

    def __init__(self, kind: str, severity: int, rng: np.random.Generator):
        self.kind, self.severity, self.rng = kind, int(severity), rng
        self.angle = float(rng.uniform(0, np.pi))
        self.cache: dict[tuple[int, int], dict] = {}

    def _for(self, h: int, w: int) -> dict:
        if (h, w) not in self.cache:
            s, scale = self.severity, w / REFERENCE
            d: dict = {}
            if self.kind == "motion":
                d["kernel"] = _motion_kernel(1 + 1.2 * s * scale, self.angle)
            elif self.kind == "glass":
                reach = (1 + s / 3) * scale
                dy, dx = (self.rng.uniform(-reach, reach, (h, w)) for _ in range(2))
                yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
                d["coords"] = (np.clip(yy + dy, 0, h - 1), np.clip(xx + dx, 0, w - 1))
                d["sigma"] = (0.4 + 0.1 * s) * scale
            elif self.kind == "fog":
                d["field"] = _smooth_field(h, w, self.rng)
            self.cache[(h, w)] = d
        return self.cache[(h, w)]

    def skip(self, shape: tuple[int, ...]) -> None:
        """Consume the random draws a frame of `shape` takes, without a frame (one the env did not render)."""
        self._for(*shape[:2])
        if self.kind == "gaussian":
            self.rng.normal(0.0, 0.015 * self.severity, shape)

    def __call__(self, img: np.ndarray) -> np.ndarray:
        h, w = img.shape[:2]
        s, d = self.severity, self._for(h, w)
        x = img.astype(np.float64) / 255.0
        if self.kind == "gaussian":
            x = x + self.rng.normal(0.0, 0.015 * s, x.shape)
        elif self.kind == "motion":
            x = np.stack([ndimage.convolve(x[..., c], d["kernel"], mode="nearest") for c in range(3)], -1)
        elif self.kind == "zoom":
            out = np.zeros_like(x)
            factors = np.linspace(1.0, 1.0 + 0.03 * s, 6)
            for f in factors:
                z = ndimage.zoom(x, (f, f, 1), order=1)
                top, left = (z.shape[0] - h) // 2, (z.shape[1] - w) // 2
                out += z[top:top + h, left:left + w]
            x = out / len(factors)
        elif self.kind == "glass":
            yy, xx = d["coords"]
            x = ndimage.gaussian_filter(x, (d["sigma"], d["sigma"], 0))
            x = np.stack([ndimage.map_coordinates(x[..., c], [yy, xx], order=1) for c in range(3)], -1)
            x = ndimage.gaussian_filter(x, (d["sigma"], d["sigma"], 0))
        elif self.kind == "fog":
            a = 0.05 * s
            haze = 0.75 + 0.25 * d["field"][..., None]
            x = (1 - a) * x + a * haze
        return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


class SensorNoisePerturbation(Perturbation):
    axis = "sensor_noise"

    def __init__(self, env, severity, adapter, kind: str | None = None):
        super().__init__(env, severity, adapter)
        if kind is not None and kind not in KINDS:
            raise ValueError(f"unknown sensor noise {kind!r}; kinds: {', '.join(KINDS)}")
        self.kind = kind
        self.degrade: Degrader | None = None
        self.frames: list[tuple[str, tuple[int, ...]]] = []  # (key, shape) of the images, as at reset

    def _apply(self, obs: dict) -> dict:
        out = dict(obs)
        for k, v in obs.items():
            if k.startswith(IMAGE_PREFIX):
                out[k] = self.degrade(v)
        return out

    def on_reset(self, obs, info, rng):
        kind = self.kind or KINDS[int(rng.integers(len(KINDS)))]
        self.degrade = Degrader(kind, self.severity, rng)
        self.drawn = {"kind": kind}
        self.frames = [(k, np.shape(v)) for k, v in obs.items() if k.startswith(IMAGE_PREFIX)]
        return self._apply(obs)

    def on_step(self, obs):
        return self._apply(obs)

    def on_unrendered_step(self, obs):
        out = dict(obs)
        for k, shape in self.frames:  # in the order `_apply` degrades them
            if k in obs:  # rendered after all (an env inside that renders every step)
                out[k] = self.degrade(obs[k])
            else:
                self.degrade.skip(shape)
        return out
