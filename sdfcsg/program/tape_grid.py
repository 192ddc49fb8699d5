"""The structure-independent evaluator with spatial pruning: per grid cell, the tape of the
items near it.

:class:`GridTapeProgram` evaluates a body with the kernel of :mod:`sdfcsg.program.tape` (one
kernel for any tree), but each point runs only the instructions of the items near it:

* the body's items (:func:`sdfcsg.program.accel.union_items` of a hard union root; any other
  body is one item) are compiled once each to a segment of instructions
  (:class:`sdfcsg.program.tape_compile.Tape` with ``items``; one parameter buffer, each node's
  parameters once);
* a uniform grid of cubic cells covers the items' lower-bound boxes
  (:func:`sdfcsg.program.bounds.bound_box`: ``f_i(p) >= alpha_i dist(p, B_i) - beta_i``) grown
  by the margin; a cell keeps item ``i`` where ``B_i`` comes within ``(m + beta_i) / alpha_i`` of
  it (per axis), and its instructions are its items' segments, each combined by a hard union
  with the value below (numpy: one box per item, then array operations over all items and
  cells, no Python loop over cells);
* at ``p``: the lane's cell (outside the grid, a cell of the unboxed items only), the loop over
  that cell's instructions, starting from the lower bound ``b(p)`` of the dropped items below
  them: ``g = min(b, f_kept)``.

Contract (``g = prog(p)``, ``f = body.distance(p)``, ``m = prog.margin`` (= ``prog.cutoff``)):

* ``g == f`` wherever ``f < m`` (so everywhere inside the solid: the sign is exact), and there
  the albedo and the atom index (:func:`sdfcsg.program.atoms.atoms` order) are the inlined
  evaluator's;
* ``m <= g <= f`` wherever ``f >= m``: a lower bound that is at least ``m``, so a sphere-tracing
  step by ``g`` is safe and at least ``m`` long; where ``g`` is the bound, the atom index is
  :data:`sdfcsg.program.atoms.NO_ATOM` and the albedo 0.

Why: for ``p`` in cell ``C``, a dropped item's box is farther than ``r_i = (m + beta_i) /
alpha_i`` from ``C``, and a path from ``p`` to the box leaves ``C`` first, so ``dist(p, B_i) >=
s + r_i`` (``s``: ``p``'s distance to ``C``'s faces) and ``f_i(p) >= m + alpha s``
(``alpha = min alpha_i``); also ``f_i(p) >= alpha dist(p, B) - beta`` (``B`` the union of the
boxes, ``beta = max beta_i``), which is at least ``m`` outside the grid. ``b`` is the larger of
the two. Up to float32 rounding (the radii are padded).

The per-call ``cutoff`` is ignored: a caller that needs ``f`` exactly below a larger value
(ambient occlusion, soft shadows: ``integrators.frame.body_frame``'s ``reach``) builds the
program with that ``margin``. A larger margin keeps more items per cell.

:class:`LeveledTapeProgram` holds the grids of several margins in one set of buffers and picks,
per point, the smallest margin that covers the call's cutoff (ambient-occlusion taps and
soft-shadow steps need exact values only below their own height or ``t / k``).

A structural edit (:meth:`GridTapeProgram.rebuild`) and a parameter change
(:meth:`GridTapeProgram.refresh`: the boxes move, the cells are binned again) change only the
buffers' contents: the kernel is the same while the capacities (powers of two, growing) hold.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import Array3f, Float, UInt32
from .accel import box_distance, tracing_cutoff, union_items
from .bounds import BIG, bound_box
from .nodes import PARAMS_LOCK, Node
from .ops import Union
from .tape import TapeProgram, _evaluate
from .tape_compile import MAX_STACK, MIN_CAPACITY, Tape, padded, pow2

#: Grid cells per boxed item (before the cap): 3 per axis per cube root of the count.
CELLS_PER_ITEM = 27
#: Most grid cells.
MAX_CELLS = 1 << 18
#: The default margin's most, in cell sizes (of the grid without it): a larger margin keeps more
#: items per cell, a smaller one makes more, shorter, steps of the march in empty cells.
CELL_MARGIN = 0.5
#: Most (item, cell) pairs of a grid: above, its cells are made larger.
MAX_PAIRS = 1 << 22
#: Slack of the binning radii for float32 rounding, in cell sizes (and 8 ulps of the coordinates).
RADIUS_PAD = 1e-4


class GridTapeProgram(TapeProgram):
    """A body evaluated by the tape kernel, each point over the items of its grid cell only (see
    the module doc for the contract).

    ``margin``: the distance below which values are exact, also the program's ``cutoff``
    (default: the smaller of :func:`sdfcsg.program.accel.tracing_cutoff` of the items' boxes and
    :data:`CELL_MARGIN` cells, computed again by :meth:`rebuild`, kept by :meth:`refresh`).
    ``cells_per_item``, ``max_cells``: the grid's resolution; ``max_pairs``: the most (item, cell)
    pairs (coarser cells above it: a large margin would put each item in many cells).

    The :class:`sdfcsg.program.tape.TapeProgram` interface: call with points,
    :meth:`sdf_albedo`, :meth:`sdf_index`, :meth:`param_values`, :meth:`refresh` after
    ``set_params`` (re-fills the parameters and bins the cells again), :meth:`rebuild` after a
    structural edit; the values are detached (derivatives: :meth:`attached`)."""

    def __init__(self, body: Node, margin: float | None = None, cells_per_item: float = CELLS_PER_ITEM,
                 max_cells: int = MAX_CELLS, max_pairs: int = MAX_PAIRS):
        if margin is not None and not (float(margin) > 0 and np.isfinite(margin)):
            raise ValueError(f"margin: expected a finite number > 0, got {margin!r}")
        self._margin_arg = None if margin is None else float(margin)
        self.cells_per_item = float(cells_per_item)
        self.max_cells = int(max_cells)
        self.max_pairs = int(max_pairs)
        self._cell_capacity = MIN_CAPACITY
        super().__init__(body)

    @property
    def cutoff(self) -> float:
        return self.margin

    # -- buffers ----------------------------------------------------------------------------------
    def rebuild(self, body: Node) -> None:
        """Compile ``body`` (a new structure) into the buffers and bin its items; capacities only grow."""
        if not isinstance(body, Node):
            raise TypeError(f"body: expected an sdfcsg node, got {type(body).__name__}")
        items = union_items(body) if isinstance(body, Union) and not body.smooth else [body]
        tape = Tape(body, items)
        # One value more than a segment needs: the one below it (the bound, then the union so far).
        stack = tape.max_stack + 1
        if stack > MAX_STACK or tape.max_points > MAX_STACK:
            raise ValueError(f"body: the tape needs a stack of {max(stack, tape.max_points)} values per "
                             f"point, more than MAX_STACK ({MAX_STACK}); balance the tree")
        if len(tape.values) >= 1 << 24:
            raise ValueError(f"body: {len(tape.values)} parameter values, more than the tape addresses (2^24)")
        self.body, self.tape, self.items = body, tape, items
        self.margin = self._margin_arg  # (None: set by _bin from the items' boxes)
        self._stack = pow2(stack, self._stack)
        self._points = pow2(tape.max_points, self._points)
        self._value_capacity = pow2(max(len(tape.values), 1), self._value_capacity)
        self._segments(tape)
        self._fill(tape.values)
        self._bin()

    def _segments(self, tape: Tape) -> None:
        """Each item's instructions joined to the value below: its segment and a hard union, or
        a lone leaf fused with the union (one instruction)."""
        t = tape.table
        words = tape.args * 256 + tape.fuse * 64 + tape.ops
        union = np.uint32(t.bool_op[Union])
        fused = np.uint32((1 + (t.bool_op[Union] - t.combine0) // 2) << 6)  # (fuse: 1 + the boolean's index)
        seg = np.asarray(tape.segments, dtype=np.int64).reshape(-1, 2)
        n = seg[:, 1] - seg[:, 0]
        lone = (n == 1) & (tape.ops[seg[:, 0]] < t.combine0) & (tape.fuse[seg[:, 0]] == 0)
        lens = np.where(lone, 1, n + 1)
        off = np.concatenate([[0], np.cumsum(lens)])
        total = int(off[-1])
        # Item i's joined words at off[i]: its segment, then the union (not for a lone leaf).
        pos = np.repeat(off[:-1], n) + (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))
        jw = np.full(total, union, dtype=np.uint32)
        ja = np.zeros(total, dtype=np.uint32)
        src = pos - np.repeat(off[:-1] - seg[:, 0], n)
        jw[pos] = words[src]
        ja[pos] = tape.atom_ids[src]
        jw[off[:-1][lone]] |= fused
        self._joined, self._joined_atoms, self._item_off, self._item_len = jw, ja, off[:-1], lens

    def refresh(self) -> None:
        """Re-fill the parameter buffer from the nodes' current values (after ``set_params``) and
        bin the cells again (the boxes move); no new kernel while the capacities hold."""
        with PARAMS_LOCK:  # (the values and the boxes of one state of the parameters)
            self._fill(self.tape.read_values())
            self._bin()

    def _bin(self) -> None:
        """The grid of the items' current boxes: per cell its instructions (``code``,
        ``atom_ids``: ``cell_start``, ``cell_end``), and the grid's numbers (``grid``)."""
        m, body = self.margin, self.body
        memo: dict = {}
        boxes = [bound_box(it, memo) for it in self.items]
        n = len(boxes)
        lo = np.full((n, 3), np.nan)
        hi = np.full((n, 3), np.nan)
        ab = np.zeros((n, 2))
        for i, b in enumerate(boxes):
            if b is not None:
                lo[i], hi[i], ab[i] = b[0], b[1], (b[2], b[3])
        boxed = (np.all(np.isfinite(lo) & np.isfinite(hi) & (np.abs(lo) < 0.5 * BIG) & (np.abs(hi) < 0.5 * BIG)
                        & (lo <= hi), axis=1) & (ab[:, 0] > 0))
        loose = np.flatnonzero(~boxed)
        idx = np.flatnonzero(boxed)
        if len(idx):
            alpha, beta = float(min(ab[idx, 0].min(), 1.0)), float(max(ab[idx, 1].max(), 0.0))
            b_lo, b_hi = lo[idx].min(axis=0), hi[idx].max(axis=0)
        else:
            alpha, beta, b_lo, b_hi = 1.0, 0.0, np.zeros(3), np.zeros(3)
        target = min(max(self.cells_per_item * len(idx), 1.0), self.max_cells)
        if m is None:  # (the boxes' union stands in for body.bounds(): one walk of the tree less)
            cut = tracing_cutoff(body, (b_lo, b_hi)) if len(idx) else tracing_cutoff(body)
            m = self.margin = min(cut, max(CELL_MARGIN * _cell_size(b_hi - b_lo, target), 1e-3))
        pad = (m + beta) / alpha
        g_lo, g_hi = b_lo - pad, b_hi + pad
        ext = g_hi - g_lo
        h = _cell_size(ext, target)
        dims = np.maximum(np.ceil(ext / h - 1e-9).astype(np.int64), 1)
        while np.prod(dims) > self.max_cells:
            h *= 1.1
            dims = np.maximum(np.ceil(ext / h - 1e-9).astype(np.int64), 1)
        while True:
            ncells = int(np.prod(dims))
            # (float32 rounding of the lanes' cells and face distances: relative to the coordinates)
            slack = RADIUS_PAD * h + 8 * float(np.finfo(np.float32).eps) * float(np.max(np.abs([g_lo, g_hi])))
            r = (m + ab[idx, 1]) / ab[idx, 0] + slack
            i0 = np.clip(np.floor((lo[idx] - r[:, None] - g_lo) / h), 0, dims - 1).astype(np.int64)
            i1 = np.clip(np.floor((hi[idx] + r[:, None] - g_lo) / h), 0, dims - 1).astype(np.int64)
            span = i1 - i0 + 1
            # A margin of many cells puts each item in many cells: larger cells keep the pairs
            # (item, cell), so the buffers and the binning time, bounded.
            if int(np.prod(span, axis=1).sum()) <= self.max_pairs or ncells == 1:
                break
            h *= 1.25
            dims = np.maximum(np.ceil(ext / h - 1e-9).astype(np.int64), 1)
        cnt = np.prod(span, axis=1)
        owner = np.repeat(np.arange(len(idx)), cnt)
        local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        sz, syz = span[owner, 2], span[owner, 1] * span[owner, 2]
        cx = i0[owner, 0] + local // syz
        cy = i0[owner, 1] + (local % syz) // sz
        cz = i0[owner, 2] + local % sz
        cell = (cx * dims[1] + cy) * dims[2] + cz
        item = idx[owner]
        if len(loose):  # in every cell, and in the cell of the points outside the grid (ncells)
            cell = np.concatenate([cell, np.repeat(np.arange(ncells + 1), len(loose))])
            item = np.concatenate([item, np.tile(loose, ncells + 1)])
        # By cell, the items in the body's order (the pairs are in item order but the loose ones).
        order = np.lexsort((item, cell)) if len(loose) else np.argsort(cell, kind="stable")
        cell, item = cell[order], item[order]
        lens = self._item_len[item]
        per_cell = np.bincount(cell, weights=lens, minlength=ncells + 1).astype(np.int64)
        ends = np.cumsum(per_cell)
        starts = ends - per_cell
        total = int(ends[-1]) if len(ends) else 0
        out_off = np.cumsum(lens) - lens
        src = np.repeat(self._item_off[item] - out_off, lens) + np.arange(total)
        if total >= 1 << 32:
            raise ValueError(f"body: {total} instructions in the grid's cells, more than it addresses")
        # origin, 1/h, h, dims (as floats), the boxes' union, m, alpha, beta, the outer cell, and
        # the first cell's index in the cell tables (0: one grid; see LeveledTapeProgram)
        grid = np.concatenate([g_lo, [1.0 / h, h], dims, b_lo, b_hi, [m, alpha, beta, ncells, 0]])
        #: numpy (instructions, atom ids, cell starts, cell ends, grid numbers): what the buffers hold.
        self.tables = (self._joined[src], self._joined_atoms[src], starts.astype(np.uint32), ends.astype(np.uint32),
                       grid.astype(np.float32))
        self.cells = ncells
        self.instructions = total
        self.dims = tuple(int(x) for x in dims)
        self._upload(*self.tables)

    def _upload(self, code, atom_ids, starts, ends, grid) -> None:
        self._capacity = pow2(max(len(code), 1), self._capacity)
        self._cell_capacity = pow2(len(starts), self._cell_capacity)
        self.code = UInt32(padded(code, self._capacity))
        self.atom_ids = UInt32(padded(atom_ids, self._capacity))
        self.cell_start = UInt32(padded(starts, self._cell_capacity))
        self.cell_end = UInt32(padded(ends, self._cell_capacity))
        self.grid = Float(grid)
        self.count = dr.opaque(UInt32, len(code))

    def param_values(self) -> list:
        """The variables the kernels read: the body's parameters and the buffers (after :meth:`refresh`)."""
        return self.body.param_values() + [self.code, self.atom_ids, self.buffer] + self.box_variables()

    def box_variables(self) -> list:
        """The grid's buffers (its cells' instruction ranges and its numbers)."""
        return [self.cell_start, self.cell_end, self.grid]

    @property
    def prunes(self) -> bool:
        """True: the work per SIMD packet depends on how many cells its lanes are in."""
        return True

    # -- evaluation -------------------------------------------------------------------------------
    def _run(self, p, albedo: bool, index: bool):
        if not isinstance(p, Array3f):
            raise TypeError(f"p: the tape evaluates float32 points (Array3f), got {type(p).__name__}")
        with dr.suspend_grad():  # (local memory is not differentiable: see sdfcsg.program.tape)
            p = Array3f(dr.detach(p))
            start, end, top = self._cell(p)
            return _evaluate(self, p, albedo, index, start, end, top)

    def _cell(self, p, base=0):
        """``(start, end, bound)`` per lane: its cell's instructions, the dropped items' lower bound
        (``base``: where the lane's grid starts in :attr:`grid`, per lane)."""
        def g(k):
            return dr.gather(Float, self.grid, base + k)

        origin = Array3f(g(0), g(1), g(2))
        inv_h, h = g(3), g(4)
        dims = Array3f(g(5), g(6), g(7))
        b_lo, b_hi = Array3f(g(8), g(9), g(10)), Array3f(g(11), g(12), g(13))
        m, alpha, beta, outer = g(14), g(15), g(16), g(17)
        q = (p - origin) * inv_h
        inside = dr.all((q >= 0.0) & (q < dims))
        f = dr.clip(dr.floor(q), 0.0, dims - 1.0)
        ix, iy, iz = UInt32(f.x), UInt32(f.y), UInt32(f.z)
        cell = dr.select(inside, (ix * UInt32(dims.y) + iy) * UInt32(dims.z) + iz, UInt32(outer)) + UInt32(g(18))
        lo = dr.fma(f, h, origin)
        s = dr.min(dr.minimum(p - lo, lo + h - p))
        bound = dr.maximum(dr.fma(alpha, dr.maximum(s, 0.0), m), dr.fma(alpha, box_distance(p, b_lo, b_hi), -beta))
        return dr.gather(UInt32, self.cell_start, cell), dr.gather(UInt32, self.cell_end, cell), bound


def _cell_size(ext: np.ndarray, cells: float) -> float:
    """The side of ``cells`` cubes of the volume of a box of sides ``ext`` (at least 1/1024 of the
    longest side)."""
    return max(float(np.prod(ext) / cells) ** (1 / 3), float(ext.max()) / 1024, 1e-6)


class _Level(GridTapeProgram):
    """One grid of a :class:`LeveledTapeProgram`: its numpy tables only (the program joins and
    uploads them), its parameter buffer the program's."""

    def _upload(self, *tables) -> None:
        pass


#: Grid numbers per grid in :attr:`GridTapeProgram.grid`.
GRID_FLOATS = 19


class LeveledTapeProgram(TapeProgram):
    """Grid tapes of one body at :data:`LEVELS` margins, in one set of buffers: a call with a
    cutoff (a number or one per point) runs, per point, the grid of the smallest margin at least
    the cutoff (the largest margin where none is), so that points that need exact values only
    close to the surface run the few items of a small margin's cells.

    Contract, for a call with cutoff ``c`` (``f`` the exact value, ``M`` the largest margin):
    the value is ``f`` where ``f < min(c, M)`` (with the albedo and atom index), and at least
    ``min(c, M)``, at most ``f``, elsewhere. Without a cutoff: ``c = M``. ``margins``: ascending,
    at most :data:`LEVELS` (fewer: the last repeated). One kernel for every tree and margins."""

    LEVELS = 3

    def __init__(self, body: Node, margins, **grid):
        ms = [float(m) for m in margins]
        if not ms or len(ms) > self.LEVELS or any(not (m > 0 and np.isfinite(m)) for m in ms) or ms != sorted(ms):
            raise ValueError(f"margins: expected 1 to {self.LEVELS} ascending finite numbers > 0, got {margins!r}")
        self.margins = tuple(ms + [ms[-1]] * (self.LEVELS - len(ms)))
        self._grid_args = grid
        self._cell_capacity = MIN_CAPACITY
        super().__init__(body)

    @property
    def cutoff(self) -> float:
        return self.margins[-1]

    def rebuild(self, body: Node) -> None:
        """The grids of ``body`` (a new structure) at the margins, joined; capacities only grow."""
        self.levels = [_Level(body, margin=m, **self._grid_args) for m in dict.fromkeys(self.margins)]
        first = self.levels[0]
        self.body, self.tape, self.items = body, first.tape, first.items
        self._stack = max(self._stack, *(g._stack for g in self.levels))
        self._points = max(self._points, *(g._points for g in self.levels))
        self._value_capacity = first._value_capacity
        self._join()

    def refresh(self) -> None:
        """After ``set_params``: every grid's values and cells, joined again (no new kernel)."""
        with PARAMS_LOCK:
            for g in self.levels:
                g.refresh()
            self._join()

    def _join(self) -> None:
        code, ids, starts, ends, grids = [], [], [], [], []
        at = cell = 0
        by_margin = {g.margin: g for g in self.levels}
        for m in self.margins:
            c, a, s, e, grid = by_margin[m].tables
            grid = grid.copy()
            grid[18] = cell
            code.append(c)
            ids.append(a)
            starts.append(s + np.uint32(at))
            ends.append(e + np.uint32(at))
            grids.append(grid)
            at += len(c)
            cell += len(s)
        self.buffer = self.levels[0].buffer
        GridTapeProgram._upload(self, np.concatenate(code), np.concatenate(ids), np.concatenate(starts),
                                np.concatenate(ends), np.concatenate(grids))

    def param_values(self) -> list:
        return self.body.param_values() + [self.code, self.atom_ids, self.buffer, self.cell_start, self.cell_end,
                                           self.grid]

    def box_variables(self) -> list:
        return [self.cell_start, self.cell_end, self.grid]

    @property
    def prunes(self) -> bool:
        return True

    # -- evaluation -------------------------------------------------------------------------------
    def __call__(self, p, cutoff=None):
        return self._run(p, False, False, cutoff)[0]

    def distance(self, p, cutoff=None):
        return self(p, cutoff)

    def sdf_albedo(self, p, cutoff=None):
        d, _, c = self._run(p, True, False, cutoff)
        return d, c

    def sdf_index(self, p, cutoff=None, albedo=False):
        return self._run(p, albedo, True, cutoff)

    def _run(self, p, albedo: bool, index: bool, cutoff=None):
        if not isinstance(p, Array3f):
            raise TypeError(f"p: the tape evaluates float32 points (Array3f), got {type(p).__name__}")
        with dr.suspend_grad():
            p = Array3f(dr.detach(p))
            level = UInt32(self.LEVELS - 1)
            if cutoff is not None:
                c = Float(dr.detach(cutoff))
                level = UInt32(0)
                for k in range(self.LEVELS - 1):  # (margins read from the buffer: no literal)
                    level += dr.select(c > dr.gather(Float, self.grid, k * GRID_FLOATS + 14), 1, 0)
            start, end, top = GridTapeProgram._cell(self, p, level * GRID_FLOATS)
            return _evaluate(self, p, albedo, index, start, end, top)
