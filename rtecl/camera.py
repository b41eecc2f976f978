"""Pinhole cameras: primary rays, presets per scene (``scenes/cameras.toml``), an automatic view."""

from __future__ import annotations

import dataclasses
import math
from importlib import resources

import numpy as np

from rtecl.errors import InputError
from rtecl.scene import Scene

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera; ``fov_deg`` is the vertical field of view, pixels are square."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    width: int = 512
    height: int = 512
    note: str = ""

    def rays(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """Primary rays through pixel centres, float32 (width*height, 8).

        Columns: ox, oy, oz, tmin (0), dx, dy, dz (unit length), tmax (+inf). Row-major, row 0
        at the top of the image. Computed in float64, then rounded once to float32.
        """
        w = self.width if width is None else int(width)
        h = self.height if height is None else int(height)
        eye = np.asarray(self.eye, np.float64)
        forward = np.asarray(self.target, np.float64) - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(self.up, np.float64))
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        half = math.tan(math.radians(self.fov_deg) / 2)
        x = ((np.arange(w) + 0.5) / w * 2 - 1) * half * (w / h)
        y = (1 - (np.arange(h) + 0.5) / h * 2) * half
        d = forward + x[None, :, None] * right + y[:, None, None] * up
        d = d.reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out = np.empty((w * h, 8), np.float64)
        out[:, 0:3] = eye
        out[:, 3] = 0.0
        out[:, 4:7] = d
        out[:, 7] = np.inf
        return out.astype(np.float32)


def _camera(p: dict) -> Camera:
    return Camera(eye=tuple(map(float, p["eye"])), target=tuple(map(float, p["target"])),
                  up=tuple(map(float, p["up"])), fov_deg=float(p["fov"]),
                  width=int(p.get("width", 512)), height=int(p.get("height", 512)), note=p.get("note", ""))


def _load(name: str) -> dict:
    return tomllib.loads(resources.files("rtecl.scenes").joinpath(name).read_text(encoding="utf-8"))


def presets() -> dict[str, Camera]:
    """The cameras of ``rtecl/scenes/cameras.toml`` by scene name."""
    return {name: _camera(p) for name, p in _load("cameras.toml").items()}


#: The name of a scene's preset among its views.
PRESET_VIEW = "preset"


def views(scene_name: str) -> dict[str, Camera]:
    """A scene's documented views by name: ``preset`` (its camera preset, if it has one) and
    the others of ``rtecl/scenes/views.toml``, which only the fidelity study's sensitivity
    sweep uses (SPEC §6 fixes the preset)."""
    out = {PRESET_VIEW: presets()[scene_name]} if scene_name in presets() else {}
    out.update({name: _camera(p) for name, p in _load("views.toml").get(scene_name, {}).items()})
    return out


def view_for(scene: Scene, view: str = PRESET_VIEW) -> Camera:
    """``camera_for(scene)`` for the preset, else the scene's documented view ``view``."""
    if view == PRESET_VIEW:
        return camera_for(scene)
    known = views(scene.name)
    if view not in known:
        raise InputError(f"scene {scene.name}: no view {view!r}; its views: {', '.join(known) or 'none'} "
                         f"(rtecl/scenes/views.toml)")
    return known[view]


def camera_for(scene: Scene) -> Camera:
    """The preset for ``scene.name`` if ``cameras.toml`` has one, else ``auto_camera(scene)``.

    Built-in scenes are named without their size suffix and keep their geometry in fixed world
    units at every size, so one preset fits all sizes.
    """
    preset = presets().get(scene.name)
    return preset if preset is not None else auto_camera(scene)


def auto_camera(scene: Scene, fov_deg: float = 45.0) -> Camera:
    """An outside view of the whole scene, for scenes without a preset.

    Rule: y is up; look at the centre of the bounding box from the direction (1, 0.6, 1.6)
    (front right, above), far enough that the bounding sphere fills the vertical field of view.
    An interior seen this way shows only its outside: interiors need a preset.
    """
    lo, hi = (b.astype(np.float64) for b in scene.bounds)
    centre = (lo + hi) / 2
    radius = max(np.linalg.norm(hi - lo) / 2, 1e-6)
    direction = np.array([1.0, 0.6, 1.6]) / np.linalg.norm([1.0, 0.6, 1.6])
    eye = centre + direction * radius / math.sin(math.radians(fov_deg) / 2)
    return Camera(eye=tuple(map(float, eye)), target=tuple(map(float, centre)), up=(0.0, 1.0, 0.0), fov_deg=fov_deg,
                  note="automatic view (no preset)")
