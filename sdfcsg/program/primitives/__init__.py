"""Primitive solids: exact signed distances after Inigo Quilez's catalogue, and mesh counterparts.

All primitives take ``center=`` (translation), ``name=`` (key prefix of their parameters) and
``albedo=`` (linear RGB in [0, 1], used by the renderer).

One module per primitive (or family: box and rounded box) holds everything about it: distance,
box, exact mesh, interior point, parameter rules and constructor function. Every module of this
package is imported here and the names in its ``__all__`` (the node classes and their
constructor functions) are the package's ``__all__``, so a new primitive is one new module.
``Primitive`` (the base class) and the rule sets ``POS``, ``NONNEG``, ``COORD`` are importable
from here too.
"""

from __future__ import annotations

import importlib
import pkgutil

from .base import COORD, NONNEG, POS, Primitive  # noqa: F401

__all__: list[str] = []


def _load_modules() -> None:
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name == "base":
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        for name in module.__all__:
            globals()[name] = getattr(module, name)
        __all__.extend(module.__all__)


_load_modules()
