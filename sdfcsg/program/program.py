"""The interface the tracer consumes: a body compiled for evaluation in kernels.

An :class:`SDFProgram` evaluates one CSG body at Dr.Jit points (``Array3f``) with a *cutoff*
``D``: the exact distance ``f`` wherever ``f < D``, a lower bound ``D <= g <= f`` elsewhere (None:
exact everywhere), which is all sphere tracing needs (:mod:`sdfcsg.tracer.trace` takes a program
wherever it takes an SDF callable, and :func:`sdfcsg.tracer.trace.first_hit` is the ray query of
a shape). It also gives the albedo, the index of the atom that decides the value
(:mod:`sdfcsg.program.atoms`, for derivatives), the opaque variables its kernels read (box
variables, parameter values: the inputs of a frozen frame) and, where it has one, a faster first
hit query (``cast``).

:class:`PlainProgram` is the plain tree (exact, no boxes);
:class:`sdfcsg.program.accel.PrunedSDF` prunes far subtrees (:func:`sdfcsg.program.accel.tracing_sdf`
keeps one per body).
"""

from __future__ import annotations

from .atoms import AttachedSDF, attached, indexed_eval
from .nodes import Node


class SDFProgram:
    """A body's evaluator for kernels (see the module doc). Subclasses set ``body`` and
    ``cutoff`` and implement :meth:`__call__`, :meth:`sdf_albedo` and :meth:`sdf_index`."""

    #: The CSG body evaluated.
    body: Node
    #: The default cutoff (a number, a callable ``p -> Float``, or None: exact).
    cutoff = None

    def __call__(self, p, cutoff=None):
        """``g(p)``: ``f`` where ``f < cutoff``, a lower bound ``>= cutoff`` elsewhere (``cutoff``
        None: the program's own; a Float per lane is fine)."""
        raise NotImplementedError

    def distance(self, p, cutoff=None):
        """The same as calling the program."""
        return self(p, cutoff)

    def sdf_albedo(self, p, cutoff=None):
        """``(g(p), albedo)``; the albedo is the plain tree's wherever ``f < cutoff``."""
        raise NotImplementedError

    def sdf_index(self, p, cutoff=None, albedo=False):
        """``(g(p), atom index, albedo or None)``: the index of the atom whose value ``g`` is
        (:func:`sdfcsg.program.atoms.atoms` order), or ``atoms.NO_ATOM`` where ``g`` is no atom's
        value (a bound, only where ``f >= cutoff``)."""
        raise NotImplementedError

    def box_variables(self) -> list:
        """The opaque variables of the program's own (boxes; not the parameters) that its kernels read."""
        return []

    def param_values(self) -> list:
        """The body's parameter variables (``body.param_values()``), which its kernels read too."""
        return self.body.param_values()

    def refresh(self) -> None:
        """Follow parameter changes (``set_params``) in what the program derived from them."""

    @property
    def prunes(self) -> bool:
        """Whether the work per SIMD packet depends on how near its lanes are to each other (the
        march then regroups rays into tiles)."""
        return False

    def cast(self, o, d, t_min, t_max, active, **kw):
        """``(t, hit, steps)`` of the first hits by a program's own query, or None (then the
        tracer marches :meth:`__call__`)."""
        return None

    def attached(self) -> AttachedSDF:
        """The differentiable evaluator over this program (:class:`sdfcsg.program.atoms.AttachedSDF`:
        the program's values, derivatives of the selected atom), kept with it."""
        return attached(self.body, self)


class PlainProgram(SDFProgram):
    """The plain tree of ``body`` as a program: exact everywhere (the cutoff is ignored)."""

    def __init__(self, body: Node):
        if not isinstance(body, Node):
            raise TypeError(f"body: expected an sdfcsg node, got {type(body).__name__}")
        self.body = body

    def __call__(self, p, cutoff=None):
        return self.body.distance(p)

    def sdf_albedo(self, p, cutoff=None):
        return self.body.distance_albedo(p)

    def sdf_index(self, p, cutoff=None, albedo=False):
        return indexed_eval(self.body, p, albedo)
