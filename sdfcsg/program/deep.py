"""Deep trees: the recursion limit that recursive walks of a tree of a given depth need."""

from __future__ import annotations

import contextlib
import functools
import sys
import threading

#: Deepest tree (nodes on the longest root-to-leaf path) that the constructors build (and
#: evaluation, bounds, meshing and serialization walk). The walks recurse once per level, a few
#: Python frames each; some callers' walks also use C stack (about 0.5 KB per level where
#: Python re-enters through C): 2,000 levels stay well within a thread's 8 MB stack. Dr.Jit
#: traces deeper kernels than that; LLVM compiles such deep ones slowly.
MAX_DEPTH = 2000
_FRAMES_PER_LEVEL = 12  # the node walks use 2-4 frames per level; upper layers' walks more
_SHALLOW = 40  # trees up to this depth need no raised limit
_LIMIT_LOCK = threading.Lock()
_LIMIT_STATE = {"active": 0, "saved": None}


@contextlib.contextmanager
def deep_tree(*nodes):
    """Context manager (or, called, decorator) letting recursive walks of the trees of ``nodes``
    run at their depth: Python's recursion limit is raised (for all threads, restored when the
    last such context exits) to cover the deepest one's walks; without nodes, to cover any tree
    (:data:`MAX_DEPTH`, which constructors enforce). The node entry points (``sdf``,
    ``sdf_albedo``, ``bounds``, ``to_dict``, ``to_manifold``) use it; upper layers wrap their own
    walks (rendering, scene files) in it: ``with deep_tree(body): ...`` or ``@deep_tree()``.
    """
    depth = max((n.depth() for n in nodes), default=MAX_DEPTH)
    if depth > MAX_DEPTH:
        raise ValueError(f"body: the tree is {depth} nodes deep, more than MAX_DEPTH ({MAX_DEPTH}); "
                         f"balance it (e.g. union(*parts) instead of chained |)")
    if depth <= _SHALLOW:
        yield
        return
    need = _stack_depth() + _FRAMES_PER_LEVEL * depth + 1000
    with _LIMIT_LOCK:
        st = _LIMIT_STATE
        if st["active"] == 0:
            st["saved"] = sys.getrecursionlimit()
        st["active"] += 1
        if sys.getrecursionlimit() < need:
            sys.setrecursionlimit(need)
    try:
        yield
    finally:
        with _LIMIT_LOCK:
            st["active"] -= 1
            if st["active"] == 0:
                sys.setrecursionlimit(st["saved"])


def _stack_depth() -> int:
    f, n = sys._getframe(), 0
    while f is not None:
        f, n = f.f_back, n + 1
    return n


def _deep(method):
    """Runs a node entry point under :func:`deep_tree` when its tree is deep."""
    @functools.wraps(method)
    def wrapper(self, *args, **kw):
        if self.depth() <= _SHALLOW:
            return method(self, *args, **kw)
        with deep_tree(self):
            return method(self, *args, **kw)
    return wrapper

