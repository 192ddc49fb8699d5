"""The editor model's structural edits: ``add``, ``wrap``, ``delete``, ``duplicate``, ``move``,
``rename``, ``set_field`` and ``select`` (a part of :class:`.model.EditorModel`).

An edit changes a working copy of the document (:meth:`TreeEdits._working_copy`, where the
occurrences of a shared node are one dict) and commits it through the scene loader, which checks
it as it would a file: the result is one undo step.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..program.nodes import check_scalar, deep_tree
from ..scene import SceneError, scene_from_dict, scene_to_dict
from ..scene_checks import json_kind
from .document import (
    BOOLEANS,
    FIELDS,
    MAX_KEY_CHARS,
    MAX_NAME_CHARS,
    MODIFIERS,
    PRIMITIVES,
    TRANSFORMS,
    EditError,
    _beside,
    _box_center_size,
    _check_str,
    _copy,
    _frame,
    _fresh,
    _index,
    _kids,
    _number_or_vec,
    _rekey,
)


class TreeEdits:
    """The structural ops of :class:`.model.EditorModel`."""

    def _working_copy(self) -> tuple[dict, dict, dict]:
        """(copy of the document, id(copied dict) -> node, id(node) -> copied dict). The
        occurrences of a shared node are ONE dict in the copy, so an edit of the node changes
        every occurrence (copies of a shared node must stay identical)."""
        memo: dict[int, dict] = {}
        node_of: dict[int, Any] = {}

        def cp(d, n):
            hit = memo.get(id(n))
            if hit is not None:
                return hit
            out = {}
            for k, v in d.items():
                if k == "children":
                    out[k] = [cp(cd, cn) for cd, cn in zip(v, n.children)]
                elif k == "child":
                    out[k] = cp(v, n.children[0])
                else:
                    out[k] = _copy(v)
            memo[id(n)] = out
            node_of[id(out)] = n
            return out

        work = {k: _copy(v) for k, v in self._doc.items() if k != "body"}
        with deep_tree(self._scene.body):
            work["body"] = cp(self._doc["body"], self._scene.body)
        return work, node_of, memo

    def _commit(self, work: dict, selection, key: str | None) -> dict:
        """Validate the edited copy with the scene loader and make it the document (one undo
        step); loader messages name ``key`` instead of the JSON path."""
        with deep_tree():
            return self._commit_deep(work, selection, key)

    def _commit_deep(self, work: dict, selection, key: str | None) -> dict:
        try:
            scene = scene_from_dict(work, base=self.folder, allow_paths=self.allow_paths)
            doc = scene_to_dict(scene, base=self.folder)
        except SceneError as e:
            msg, key = _rekey(e, key)
            raise EditError(msg, key) from None
        except (ValueError, TypeError, OverflowError, RecursionError) as e:
            raise EditError(str(e), None) from None
        index = _index(doc, scene.body)
        if doc == self._doc:
            self.selection = self._valid_selection(selection)
            return {"structural": False}
        old = {"doc": self._doc, "structure": self._structure, "selection": self.selection}
        self._install(doc, scene, index=index)
        self.selection = self._valid_selection(selection)
        self._push({"kind": "doc", "old": old["doc"], "new": doc, "old_structure": old["structure"],
                    "new_structure": self._structure, "old_selection": old["selection"],
                    "new_selection": self.selection})
        return {"structural": True}

    def _taken(self) -> set:
        return set(self._nodes)

    @staticmethod
    def _set_slot(work, chain, path, new) -> None:
        if not path:
            work["body"] = new
        elif "children" in chain[-2]:
            chain[-2]["children"][path[-1]] = new
        else:
            chain[-2]["child"] = new

    @staticmethod
    def _replace_everywhere(work, old, new) -> None:
        """Every slot holding the dict ``old`` holds ``new`` instead."""
        if work["body"] is old:
            work["body"] = new
        seen = set()
        stack = [work["body"]]
        while stack:
            d = stack.pop()
            if id(d) in seen:
                continue
            seen.add(id(d))
            if "children" in d:
                d["children"] = [new if c is old else c for c in d["children"]]
                stack.extend(d["children"])
            elif "child" in d:
                if d["child"] is old:
                    d["child"] = new
                stack.append(d["child"])

    @staticmethod
    def _find(work, target) -> list[int] | None:
        """The first path (depth first) of the dict ``target`` in ``work``."""
        stack = [(work["body"], [])]
        seen = set()
        while stack:
            d, p = stack.pop()
            if d is target:
                return p
            if id(d) in seen:
                continue
            seen.add(id(d))
            kids = _kids(d)
            stack.extend((c, p + [i]) for i, c in reversed(list(enumerate(kids))))
        return None

    def _detach(self, work, chain, path) -> None:
        """Remove the occurrence at ``path`` from ``work``: a boolean left with one child is
        replaced by it, a transform or modifier left empty goes too."""
        while True:
            if not path:
                raise EditError("path: cannot remove the root (the scene needs one solid)", "path")
            parent = chain[-2]
            if "children" in parent:
                parent["children"].pop(path[-1])
                if len(parent["children"]) == 1:
                    self._replace_everywhere(work, parent, parent["children"][0])
                return
            path, chain = path[:-1], chain[:-1]

    def _work_chain(self, memo, nodes) -> list[dict]:
        return [memo[id(n)] for n in nodes]

    def _new_primitive(self, type_name, center, taken, field: str) -> dict:
        if not isinstance(type_name, str) or type_name not in PRIMITIVES:
            shown = repr(type_name)[:60] if isinstance(type_name, str) else json_kind(type_name)
            raise EditError(f"{field}: unknown primitive type {shown} (known: {', '.join(PRIMITIVES)})", field)
        name = _fresh(type_name, taken)
        taken.add(name)
        return {"type": type_name, "name": name, "center": [float(x) for x in center]}

    def _op_add(self, op):
        parent = op.get("parent")
        work, node_of, memo = self._working_copy()
        taken = self._taken()
        if self.selection is not None:
            _, snodes = self._resolve(self.selection)
        else:
            snodes = [self._scene.body]
        world = _beside(snodes, op.get("type"))
        if parent is None:
            root = work["body"]
            new = self._new_primitive(op.get("type"), world, taken, "type")
            if root.get("type") == "union" and "k" not in root:
                root["children"].append(new)
                path = [len(root["children"]) - 1]
            else:
                work["body"] = {"type": "union", "children": [root, new]}
                path = [1]
        else:
            dicts, nodes = self._resolve(parent, "parent")
            pd = memo[id(nodes[-1])]
            if pd.get("type") not in ("union", "intersection"):
                what = "a difference takes exactly two shapes" if pd.get("type") == "difference" else \
                    f"a {pd.get('type')} is not a union or intersection"
                raise EditError(f"parent: cannot add to {parent}: {what}", "parent")
            M, t = _frame(nodes)
            local = np.linalg.solve(M, world - t)
            new = self._new_primitive(op.get("type"), local, taken, "type")
            pd["children"].append(new)
            path = list(parent) + [len(pd["children"]) - 1]
        return self._commit(work, path, "type")

    def _op_wrap(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        kind = op.get("type")
        kinds = BOOLEANS + TRANSFORMS + MODIFIERS
        if not isinstance(kind, str) or kind not in kinds:
            shown = repr(kind)[:60] if isinstance(kind, str) else json_kind(kind)
            raise EditError(f"type: cannot wrap in {shown} (one of {', '.join(kinds)})", "type")
        work, node_of, memo = self._working_copy()
        chain = self._work_chain(memo, nodes)
        target = chain[-1]
        center, size = _box_center_size(nodes[-1])
        if kind in BOOLEANS:
            k = self._checked(check_scalar, op.get("k", 0.0), "k", nonnegative=True, length=True)
            beside = center + np.array([0.5 * size, 0.0, 0.0])
            other = self._new_primitive(op.get("with", "sphere"), beside, self._taken(), "with")
            new = {"type": kind, "children": [target, other]}
            if k > 0:
                new["k"] = k
        elif kind == "translate":
            new = {"type": kind, "offset": [0.0, 0.0, 0.0], "child": target}
        elif kind == "rotate":
            new = {"type": kind, "angle": 0.0, "axis": [0.0, 0.0, 1.0], "child": target}
        elif kind == "scale":
            new = {"type": kind, "factor": 1.0, "child": target}
        elif kind == "mirror":
            new = {"type": kind, "axis": [1.0, 0.0, 0.0], "child": target}
        else:
            new = {"type": kind, "radius" if kind == "round" else "thickness": 0.05 * size, "child": target}
        self._set_slot(work, chain, path, new)
        return self._commit(work, path, "type")

    def _op_delete(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        work, node_of, memo = self._working_copy()
        self._detach(work, self._work_chain(memo, nodes), path)
        return self._commit(work, None, "path")

    def _op_duplicate(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        work, node_of, memo = self._working_copy()
        chain = self._work_chain(memo, nodes)
        taken = self._taken()
        renames: dict[str, str] = {}
        ids = {d["id"] for d in self._all_dicts() if "id" in d}

        def clone(d, seen):
            hit = seen.get(id(d))
            if hit is not None:  # shared inside the copy: stays shared there
                return hit
            out = {k: _copy(v) for k, v in d.items() if k not in ("children", "child")}
            if "name" in out:
                out["name"] = renames.setdefault(out["name"], _fresh(out["name"], taken))
                taken.add(out["name"])
            if "id" in out:
                out["id"] = _fresh(out["id"] + "_copy", ids)
                ids.add(out["id"])
            if "children" in d:
                out["children"] = [clone(c, seen) for c in d["children"]]
            elif "child" in d:
                out["child"] = clone(d["child"], seen)
            seen[id(d)] = out
            return out

        with deep_tree(nodes[-1]):
            copy = clone(chain[-1], {})
        parent = chain[-2] if path else None
        if parent is not None and parent.get("type") in ("union", "intersection"):
            parent["children"].insert(path[-1] + 1, copy)
            sel = path[:-1] + [path[-1] + 1]
        else:
            self._set_slot(work, chain, path, {"type": "union", "children": [chain[-1], copy]})
            sel = path + [1]
        return self._commit(work, sel, "path")

    def _all_dicts(self):
        for ds in self._occ.values():
            yield ds[0]

    def _op_move(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        pdicts, pnodes = self._resolve(op.get("parent"), "parent")
        index = op.get("index", None)
        if not path:
            raise EditError("path: cannot move the root", "path")
        if any(n is nodes[-1] for n in pnodes) or id(pnodes[-1]) in {id(n) for n in nodes[-1].walk()}:
            raise EditError("parent: cannot move a node into its own subtree", "parent")
        work, node_of, memo = self._working_copy()
        chain = self._work_chain(memo, nodes)
        target, pd = chain[-1], memo[id(pnodes[-1])]
        kind = pd.get("type")
        if kind not in BOOLEANS:
            raise EditError(f"parent: {op.get('parent')} is a {kind}, not a boolean", "parent")
        same = chain[-2] is pd
        if kind == "difference" and not same:
            raise EditError("parent: a difference takes exactly two shapes", "parent")
        if same:
            pd["children"].pop(path[-1])
        else:
            self._detach(work, chain, path)
        n = len(pd["children"])
        if index is None:
            index = n
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index <= n:
            raise EditError(f"index: expected an integer in [0, {n}], got {repr(index)[:40]}", "index")
        pd["children"].insert(index, target)
        ppath = self._find(work, pd)
        return self._commit(work, None if ppath is None else ppath + [index], "parent")

    def _op_rename(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        name = _check_str(op.get("name"), "name", MAX_NAME_CHARS)
        node = nodes[-1]
        if not name or "." in name or name != name.strip() or any(ord(c) < 32 for c in name):
            raise EditError(f"name: expected a non-empty name without '.', spaces at its ends or control "
                            f"characters, got {name!r}", "name")
        if name == node.name:
            return {"structural": False}
        owner = self._nodes.get(name)
        if owner is not None and owner is not node:
            raise EditError(f"name: {name!r} is already used by another node", "name")
        work, node_of, memo = self._working_copy()
        d = memo[id(node)]
        d["name"] = name
        d.pop("id", None)
        return self._commit(work, self.selection, "name")

    def _op_set_field(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        node = nodes[-1]
        field = _check_str(op.get("field"), "field", MAX_KEY_CHARS)
        allowed = FIELDS.get(node.type_name, ())
        key = f"{self._key_of[id(node)]}.{field}"
        if field not in allowed:
            hint = f" (fields: {', '.join(allowed)})" if allowed else ""
            raise EditError(f"{key}: not a field of a {node.type_name}{hint}; parameters are set with 'set'",
                            "field")
        value = op.get("value")
        work, node_of, memo = self._working_copy()
        d = memo[id(node)]
        if field == "k":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise EditError(f"{key}: expected a number, got {json_kind(value)}", key)
            k = self._checked(check_scalar, value, key, nonnegative=True, length=True)
            if k == 0:
                d.pop("k", None)
            else:
                d["k"] = k
        else:
            d[field] = _number_or_vec(value, key)
        return self._commit(work, self.selection, key)

    def _op_select(self, op):
        path = op.get("path")
        if path is None:
            self.selection = None
        else:
            self._resolve(path)
            self.selection = list(path)
        return {"structural": False}
