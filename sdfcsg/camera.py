"""Pinhole camera description shared by the renderer and the scene file."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .nodes import check_scalar, check_vec3


@dataclass(frozen=True)
class Camera:
    """Perspective camera looking from ``origin`` at ``target``.

    ``fov`` is the horizontal field of view in degrees, as Mitsuba's ``perspective`` sensor
    (``fov_axis = "x"``), oriented with ``look_at(origin, target, up)``.
    """

    origin: tuple = (4.0, 3.0, 2.0)
    target: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 0.0, 1.0)
    fov: float = 40.0

    def __post_init__(self):
        o = check_vec3(self.origin, "origin")
        t = check_vec3(self.target, "target")
        u = check_vec3(self.up, "up", nonzero=True)
        fov = check_scalar(self.fov, "fov")
        if not 0 < fov < 180:
            raise ValueError(f"fov: must lie in (0, 180) degrees, got {fov}")
        if np.linalg.norm(t - o) == 0:
            raise ValueError("target: must differ from origin")
        if np.linalg.norm(np.cross(t - o, u)) < 1e-9 * np.linalg.norm(t - o) * np.linalg.norm(u):
            raise ValueError("up: must not be parallel to the viewing direction")
        object.__setattr__(self, "origin", tuple(o.tolist()))
        object.__setattr__(self, "target", tuple(t.tolist()))
        object.__setattr__(self, "up", tuple(u.tolist()))
        object.__setattr__(self, "fov", fov)

    def to_dict(self) -> dict:
        return {"origin": list(self.origin), "target": list(self.target), "up": list(self.up), "fov": self.fov}

    def sensor_dict(self, resolution=(256, 256), spp=4, film_extra: dict | None = None) -> dict:
        """A Mitsuba ``perspective`` sensor dictionary for this camera."""
        import mitsuba as mi

        w, h = resolution
        film = {"type": "hdrfilm", "width": int(w), "height": int(h), "rfilter": {"type": "box"},
                "pixel_format": "rgb"}
        film.update(film_extra or {})
        return {
            "type": "perspective", "fov": self.fov, "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(self.origin), target=list(self.target),
                                                       up=list(self.up)),
            "sampler": {"type": "independent", "sample_count": int(spp)},
            "film": film,
        }
