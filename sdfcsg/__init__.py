"""sdfcsg: differentiable CSG on signed distance functions, sphere-traced in Mitsuba 3.

>>> import sdfcsg as sc
>>> body = (sc.sphere(1.0) & sc.box(1.6)) - sc.cylinder(0.4, 3.0)
>>> body.sdf([[0, 0, 0]])   # inside the hole
"""

from ._llvm import LLVMError, ensure_llvm as _ensure_llvm

LLVM_PATH = _ensure_llvm()

from .camera import Camera  # noqa: E402
from .nodes import DEFAULT_ALBEDO, DEFAULT_SEGMENTS, REGISTRY, Node, NoExactMeshError  # noqa: E402
from .ops import (Difference, Intersection, Round, Shell, Union, difference, intersection,  # noqa: E402
                  union)
from .primitives import (Box, Capsule, Cone, Cylinder, Ellipsoid, Plane, RoundedBox, Sphere, Torus,  # noqa: E402
                         box, capsule, cone, cylinder, ellipsoid, halfspace, plane, rounded_box,
                         sphere, torus)
from .transforms import Mirror, Rotate, Scale, Translate  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "LLVMError", "LLVM_PATH", "Camera", "DEFAULT_ALBEDO", "DEFAULT_SEGMENTS", "REGISTRY", "Node",
    "NoExactMeshError", "Difference", "Intersection", "Round", "Shell", "Union", "difference",
    "intersection", "union", "Box", "Capsule", "Cone", "Cylinder", "Ellipsoid", "Plane", "RoundedBox",
    "Sphere", "Torus", "box", "capsule", "cone", "cylinder", "ellipsoid", "halfspace", "plane",
    "rounded_box", "sphere", "torus", "Mirror", "Rotate", "Scale", "Translate",
]
