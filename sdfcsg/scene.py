"""Scene = CSG body + camera + lights, and the versioned JSON scene file.

The loader/saver (``load_scene``, ``save_scene``, ``SceneError``) is filled in by issue 2's
scene-file work; the :class:`Scene` container is shared with the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .camera import Camera
from .nodes import Node


@dataclass
class Scene:
    """A CSG ``body`` with an optional ``camera`` and ``lights``.

    ``lights``: list of Mitsuba emitter dictionaries (``{"type": "directional", ...}``); ``None``
    means the renderer's default lighting. ``background``: RGB radiance of rays that miss, or None.
    ``extra_shapes``: native Mitsuba shape dictionaries (e.g. a floor) by id.
    """

    body: Node
    camera: Camera | None = None
    lights: list[dict] | None = None
    background: tuple | None = None
    extra_shapes: dict[str, dict] = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.body, Node):
            raise TypeError(f"body: expected an sdfcsg node, got {type(self.body).__name__}")
        if self.camera is not None and not isinstance(self.camera, Camera):
            raise TypeError(f"camera: expected sdfcsg.Camera, got {type(self.camera).__name__}")
