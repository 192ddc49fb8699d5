"""sdfcsg: differentiable CSG on signed distance functions, sphere-traced in Mitsuba 3.

>>> import sdfcsg as sc
>>> body = (sc.sphere(1.0) & sc.box(1.6)) - sc.cylinder(0.4, 3.0)
>>> body.sdf([[0, 0, 0]])   # inside the hole
"""

# isort: off
# The libLLVM check must run before anything imports drjit.
from ._llvm import LLVMError, ensure_llvm as _ensure_llvm

LLVM_PATH = _ensure_llvm()
# isort: on

from . import mesh  # noqa: E402, F401  (attaches Node.to_mesh and Node.export)
from .backend import VariantError  # noqa: E402
from .backend import set_default_variant as _set_default_variant  # noqa: E402
from .camera import Camera  # noqa: E402
from .compare import compare  # noqa: E402

# ``sdfcsg.fit`` is the function; the module is ``sys.modules["sdfcsg.fit"]``.
from .fit import FitConfig, FitError, FitResult, fit  # noqa: E402
from .incremental import EditView  # noqa: E402
from .program import primitives as _primitives  # noqa: E402
from .program.nodes import DEFAULT_ALBEDO, DEFAULT_SEGMENTS, REGISTRY, Node, NoExactMeshError  # noqa: E402
from .program.ops import Difference, Intersection, Round, Shell, Union, difference, intersection, union  # noqa: E402

# Every primitive class and constructor (sphere, Sphere, ...), as the primitives package lists them.
from .program.primitives import *  # noqa: E402, F403
from .program.transforms import Mirror, Rotate, Scale, Translate  # noqa: E402

# ``sc.render`` and ``sc.compare`` are the functions; their modules stay reachable with
# ``from sdfcsg.render import ...`` (``sys.modules["sdfcsg.render"]``).
from .render import csg_shape, load_image, load_mitsuba_scene, param_key, render, save_image, scene_dict  # noqa: E402
from .scene import Scene, SceneError, load_scene, save_scene, scene_from_dict, scene_to_dict  # noqa: E402

# ``mi.*`` calls made before any sdfcsg call (README snippets) need a variant: set the one
# sdfcsg renders with, unless the user chose one already.
_set_default_variant()

__version__ = "0.1.0"

__all__ = [
    "LLVMError", "LLVM_PATH", "VariantError", "Camera", "DEFAULT_ALBEDO", "DEFAULT_SEGMENTS", "REGISTRY", "Node",
    "NoExactMeshError", "Difference", "Intersection", "Round", "Shell", "Union", "difference",
    "intersection", "union", *_primitives.__all__, "Mirror", "Rotate", "Scale", "Translate",
    "Scene", "SceneError", "load_scene", "save_scene", "scene_from_dict", "scene_to_dict",
    "csg_shape", "load_image", "load_mitsuba_scene", "param_key", "render", "save_image", "scene_dict",
    "compare", "fit", "FitConfig", "FitResult", "FitError", "EditView",
]
