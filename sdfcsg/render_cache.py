"""Loaded scenes of :func:`sdfcsg.render` kept by structure and settings.

A new user renders in a loop with the one-call API, building a fresh body each time (the same
structure, new values). Loading a scene and recording its frame cost several frames each, so
:class:`SceneCache` keeps the scenes it loaded: a call whose body has the structure of an earlier
one (:func:`body_key`) and whose settings are the same writes the new values into the kept
scene's body and replays its recorded frame. The image is the one a freshly loaded scene gives,
bit for bit: where the new values change more than the parameters a kernel reads (the body's
bounds, from which the tracing cutoff, the proxy box and the lights' reach follow; the layout of
the pruned evaluator, :meth:`sdfcsg.program.accel.PrunedSDF.layout`), the scene is loaded afresh.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from .backend import Array3f, Float, mitsuba
from .program import accel
from .program.nodes import PARAMS_LOCK, Node

#: Loaded scenes a :class:`SceneCache` keeps by default (least recently used first out).
SIZE = 4

#: Keys of light and shape dicts whose value names a file, which may change on disk.
_FILE_KEYS = ("filename",)


class Unkeyable(Exception):
    """A value the cache cannot compare safely (a Mitsuba object, a file name, ...)."""


def plain_key(v):
    """A hashable copy of a plain value (dicts, lists, numbers, strings, None) that tells apart
    what Python's ``==`` does not (``1``, ``1.0`` and ``True``; ``0.0`` and ``-0.0``);
    :class:`Unkeyable` for anything else."""
    t = type(v)
    if v is None or t is bool or t is str:
        return (t.__name__, v)
    if t is int:
        return ("int", v)
    if t is float:
        return ("float", v.hex())
    if isinstance(v, np.ndarray) and v.dtype.kind in "biuf":
        return ("ndarray", v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, np.generic) and v.dtype.kind in "biuf":
        return ("npscalar", v.dtype.str, v.tobytes())
    if t is list or t is tuple:
        return (t.__name__, tuple(plain_key(x) for x in v))
    if t is dict:
        if any(type(k) is not str or k in _FILE_KEYS for k in v):
            raise Unkeyable
        return ("dict", tuple((k, plain_key(x)) for k, x in v.items()))
    raise Unkeyable


def body_key(body: Node) -> tuple:
    """What a loaded scene and its recorded frames depend on in ``body`` besides its parameter
    values: per node (in walk order) its type, name, children (by walk position, so shared
    subtrees count), parameter names and kinds, and the other fields its constructor set
    (``smooth``, a rotation's ``axis``, ...)."""
    nodes = list(body.walk())
    index = {id(n): i for i, n in enumerate(nodes)}
    out = []
    for n in nodes:
        d = n.__dict__
        fields = tuple((k, plain_key(d[k])) for k in sorted(d.get("_sealed", ())) if k not in ("name", "children"))
        out.append((type(n), n.name, tuple(index[id(c)] for c in n.children),
                    tuple((k, type(v)) for k, v in n.own_params().items()), fields))
    return tuple(out)


def _values(body: Node) -> list:
    """The parameter values of ``body``, one tuple of float32 components (or bytes) per variable,
    read element by element (for hundreds of parameters less than keeping them as a memo)."""
    out = []
    for v in body.param_values():
        if isinstance(v, Float):
            out.append((v[0],))
        elif isinstance(v, Array3f):
            out.append((v.x[0], v.y[0], v.z[0]))
        else:
            out.append(np.asarray(v).tobytes())
    return out


def _bounds(body: Node) -> bytes:
    lo, hi = body.subtree_memo("bounds", body.bounds)  # (the memo the integrator's frame reads)
    return np.asarray(lo, dtype=np.float64).tobytes() + np.asarray(hi, dtype=np.float64).tobytes()


def _layout(scene, body: Node):
    """The layout of the pruned evaluator a loaded scene traces ``body`` with (None: not pruned)."""
    if not getattr(scene.integrator(), "prune", False):
        return None
    return accel.tracing_sdf(body, refresh=False).layout()


class _Entry:
    """A kept scene, the body copy it shows, and that copy's bounds, values and layout."""

    __slots__ = ("scene", "body", "bounds", "values", "layout")

    def __init__(self, scene, body):
        self.scene, self.body = scene, body
        self.bounds, self.values, self.layout = _bounds(body), _values(body), _layout(scene, body)

    def take_values(self, body: Node) -> bool:
        """Give the copy the values of ``body`` (the same structure); False where the loaded
        scene and its recorded frames do not fit them (the entry is then unusable)."""
        values = _values(body)
        if values == self.values:
            return True  # the copy holds these values already
        mi = mitsuba()
        copy = self.body
        for mine, theirs, old, new in zip(copy.param_values(), body.param_values(), self.values, values):
            if old != new:  # (unchanged variables keep the memos of their subtrees: bounds, boxes)
                mi.set_property(mine, theirs)  # (the variables themselves, as mi.traverse writes them)
        self.values = values
        if _bounds(copy) != self.bounds:
            return False
        if self.layout is None:
            return True
        try:
            # The refit the frame would make (kept: the frame finds it done).
            pr = accel.tracing_sdf(copy, bounds=copy.subtree_memo("bounds", copy.bounds))
        except ValueError:  # a pruned subtree became unbounded: a new evaluator treats it otherwise
            return False
        return pr.layout() == self.layout and pr.hierarchy_fits()


class SceneCache:
    """Loaded scenes reused for bodies of the same structure and settings (see the module doc).

    At most ``size`` scenes (``size = 0``: off), each loaded for a private copy of the body it was
    first rendered with (``Node.copy``), so a user's node is never kept. :meth:`render` with a
    ``key`` (the body's :func:`body_key` and every setting that goes into the scene) that matches
    an entry copies the new values into that copy and renders its scene. Used under
    :data:`sdfcsg.program.nodes.PARAMS_LOCK`, as every frame is. Changing the module constants of
    the integrator or of the pruned evaluator (``accel.LEAF_SIZE``, ...) between calls needs
    :meth:`clear`.
    """

    def __init__(self, size: int = SIZE):
        self.size = size
        self._entries: OrderedDict = OrderedDict()
        self.hits = 0
        self.misses = 0

    def clear(self) -> None:
        """Drop every kept scene (and reset the counts)."""
        with PARAMS_LOCK:
            self._entries.clear()
            self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    def info(self) -> dict:
        """``{"hits", "misses", "entries", "size"}``."""
        return {"hits": self.hits, "misses": self.misses, "entries": len(self._entries), "size": self.size}

    def render(self, body: Node, key: tuple, load, frame):
        """``frame(scene)`` of a kept scene showing ``body``'s values, or of ``load(copy)``: a scene
        newly loaded for a copy of ``body`` (then kept under ``key``)."""
        with PARAMS_LOCK:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                if entry.take_values(body):
                    self.hits += 1
                    try:
                        return frame(entry.scene)
                    except BaseException:
                        self._entries.pop(key, None)
                        raise
                self._entries.pop(key, None)  # the values need a scene of their own
            self.misses += 1
            copy = body.copy()
            scene = load(copy)
            img = frame(scene)
            if self.size > 0:
                self._entries[key] = _Entry(scene, copy)
                while len(self._entries) > self.size:
                    self._entries.popitem(last=False)
            return img
