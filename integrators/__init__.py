"""Mitsuba plugins of sdfcsg (installed as ``sdfcsg.integrators``).

Importing this package (after ``mi.set_variant``) registers the ``sdfcsg_body`` shape (a CSG body's
proxy, ``csg_shape``) and the ``sdfcsg`` sphere-tracing integrator (``sphere_tracer``). Its frames
are explicit objects (``frame``); tracing (``surface``), shading (``shading``), the silhouette
term (``silhouette``) and incremental frames (``edits``) take them as arguments; ``mitsuba_fork``
holds every fork of Mitsuba code.
"""

from sdfcsg.backend import set_default_variant as _set_default_variant

_set_default_variant()  # the plugins subclass variant-specific Mitsuba classes

from . import csg_shape, sphere_tracer  # noqa: E402, F401  (registration happens on import)
from .csg_shape import register_body  # noqa: F401, E402
from .frame import BodyFrame, Frame  # noqa: F401, E402
from .shading import is_environment  # noqa: F401, E402
from .sphere_tracer import SphereTracer  # noqa: F401, E402
