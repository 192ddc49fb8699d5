"""Mitsuba plugins of sdfcsg (installed as ``sdfcsg.integrators``).

Importing this package (after ``mi.set_variant``) registers the ``sdfcsg_body`` shape (a CSG body's
proxy) and the ``sdfcsg`` sphere-tracing integrator.
"""

import mitsuba as _mi

if _mi.variant() is None:  # the plugins subclass variant-specific Mitsuba classes
    _mi.set_variant("llvm_ad_rgb")

from . import csg_shape, sphere_tracer  # noqa: E402, F401  (registration happens on import)
from .csg_shape import register_body  # noqa: F401, E402
from .sphere_tracer import SphereTracer  # noqa: F401, E402
