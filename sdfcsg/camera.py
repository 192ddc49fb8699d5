"""Pinhole camera description shared by the renderer and the scene file."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .program.nodes import check_scalar, check_vec3

#: Derived clip planes: the near plane at this fraction of the distance to the scene's box ...
NEAR_FRACTION = 1e-3
#: ... (a camera inside the box: this fraction of the scene's size), and never nearer than
#: this fraction of the far plane (float32 projection).
NEAR_INSIDE = 1e-6
NEAR_FAR_RATIO = 1e-12
#: Derived far plane: this many times the distance to the box's farthest corner, so that bodies
#: edited or fitted after loading (bigger, further away) stay in view (a ray tracer has no depth
#: buffer whose precision a far plane would spoil).
FAR_REACH = 1e3
#: Unbounded scene boxes (a half-space) are cut at this many times the scene's finite size.
UNBOUNDED_REACH = 1e4


@dataclass(frozen=True)
class Camera:
    """Perspective camera looking from ``origin`` at ``target``.

    ``fov`` is the horizontal field of view in degrees, as Mitsuba's ``perspective`` sensor
    (``fov_axis = "x"``), oriented with ``look_at(origin, target, up)`` (computed in double
    precision, so any non-zero ``up`` not parallel to the view works, whatever its length).
    ``near_clip``, ``far_clip``: distances of the clip planes; ``None`` (the default): derived at
    render time from the bounds of the body and the native shapes (:meth:`clip_range`), so that
    scenes of any scale are neither cut off nor lost behind the near plane.
    """

    origin: tuple = (4.0, 3.0, 2.0)
    target: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 0.0, 1.0)
    fov: float = 40.0
    near_clip: float | None = None
    far_clip: float | None = None

    def __post_init__(self):
        o = check_vec3(self.origin, "origin")
        t = check_vec3(self.target, "target")
        u = check_vec3(self.up, "up", nonzero=True)
        fov = check_scalar(self.fov, "fov")
        if not 0 < fov < 180:
            raise ValueError(f"fov: must lie in (0, 180) degrees, got {fov}")
        d = t - o
        dist = float(np.linalg.norm(d))
        if dist == 0:
            raise ValueError("target: must differ from origin")
        # The view direction comes from t - o: it needs more than a few ulps of the coordinates.
        scale = float(max(np.max(np.abs(o)), np.max(np.abs(t))))
        if dist < 2**20 * np.spacing(scale):
            raise ValueError(f"target: {dist:.3g} from origin is too close for the precision of the coordinates "
                             f"(about {scale:.3g}); move it further away")
        un = u / np.max(np.abs(u))  # scale-free: up = (0, 0, 1e-30) is (0, 0, 1)
        if np.linalg.norm(np.cross(d / dist, un / np.linalg.norm(un))) < 1e-6:
            raise ValueError("up: must not be parallel to the viewing direction")
        near, far = (self._clip(v, name) for v, name in ((self.near_clip, "near_clip"), (self.far_clip, "far_clip")))
        if near is not None and far is not None and not near < far:
            raise ValueError(f"far_clip: must be greater than near_clip ({near}), got {far}")
        object.__setattr__(self, "origin", tuple(o.tolist()))
        object.__setattr__(self, "target", tuple(t.tolist()))
        object.__setattr__(self, "up", tuple(u.tolist()))
        object.__setattr__(self, "fov", fov)
        object.__setattr__(self, "near_clip", near)
        object.__setattr__(self, "far_clip", far)

    @staticmethod
    def _clip(v, name):
        if v is None:
            return None
        v = check_scalar(v, name)
        f32 = np.finfo(np.float32)
        if not f32.tiny * 2**24 <= v <= f32.max / 2**24:
            raise ValueError(f"{name}: must be a distance > 0 within float32 range (or None: derived), got {v}")
        return v

    def to_dict(self) -> dict:
        d = {"origin": list(self.origin), "target": list(self.target), "up": list(self.up), "fov": self.fov}
        for k in ("near_clip", "far_clip"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        return d

    def clip_range(self, lo=None, hi=None) -> tuple[float | None, float | None]:
        """``(near_clip, far_clip)`` for a scene inside the box ``[lo, hi]`` (infinite sides allowed):
        the values set, else the far plane at :data:`FAR_REACH` times the distance to the box's
        farthest corner and the near plane at :data:`NEAR_FRACTION` of the distance to the box
        (a camera inside: :data:`NEAR_INSIDE` of the scene's size). Without a box: the values set
        (None: Mitsuba's)."""
        if lo is None or hi is None:
            return self.near_clip, self.far_clip
        o, t = np.asarray(self.origin), np.asarray(self.target)
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):  # nothing to see: around the target
            lo = hi = t
        size = max(float(np.linalg.norm(t - o)),
                   float(np.linalg.norm(np.where(np.isfinite(hi), hi, o) - np.where(np.isfinite(lo), lo, o))))
        lo = np.where(np.isfinite(lo), lo, o - UNBOUNDED_REACH * size)
        hi = np.where(np.isfinite(hi), hi, o + UNBOUNDED_REACH * size)
        dmin = float(np.linalg.norm(o - np.clip(o, lo, hi)))
        dmax = float(np.linalg.norm(np.maximum(np.abs(lo - o), np.abs(hi - o))))
        far = self.far_clip
        if far is None:
            far = FAR_REACH * max(dmax, dmin, 1e-6 * size)
            if self.near_clip is not None:
                far = max(far, 2 * self.near_clip)
        near = self.near_clip
        if near is None:
            near = NEAR_FRACTION * dmin if dmin > 0 else NEAR_INSIDE * size
            near = min(max(near, NEAR_FAR_RATIO * far), 0.5 * far)
        return float(near), float(far)

    def look_at(self):
        """The camera-to-world ``mi.ScalarTransform4f``, computed in double precision."""
        import mitsuba as mi

        T = mi.ScalarTransform4d().look_at(origin=list(self.origin), target=list(self.target), up=list(self.up))
        return mi.ScalarTransform4f(np.array(T.matrix, dtype=np.float64).tolist())

    def sensor_dict(self, resolution=(256, 256), spp=4, film_extra: dict | None = None, bounds=None) -> dict:
        """A Mitsuba ``perspective`` sensor dictionary for this camera; ``bounds``: ``(lo, hi)`` of
        the scene, from which unset clip planes are derived (:meth:`clip_range`)."""
        w, h = resolution
        film = {"type": "hdrfilm", "width": int(w), "height": int(h), "rfilter": {"type": "box"},
                "pixel_format": "rgb"}
        film.update(film_extra or {})
        d = {
            "type": "perspective", "fov": self.fov, "fov_axis": "x", "to_world": self.look_at(),
            "sampler": {"type": "independent", "sample_count": int(spp)},
            "film": film,
        }
        near, far = self.clip_range(*(bounds if bounds is not None else (None, None)))
        if near is not None:
            d["near_clip"] = near
        if far is not None:
            d["far_clip"] = far
        return d
