"""The editor model's undo stack: entries, undo and redo (a part of :class:`.model.EditorModel`).

An entry is ``{"kind": "values", "changes": {key: (old, new)}, "group"}``, ``{"kind": "lights",
"old", "new"}`` or ``{"kind": "doc", "old", "new", "old_structure", "new_structure",
"old_selection", "new_selection"}``, with a ``serial`` that tells whether the document is dirty.
"""

from __future__ import annotations

from ..program.nodes import deep_tree
from ..scene import SceneError, scene_from_dict
from .document import EditError

#: Undo steps kept (older ones are forgotten).
MAX_UNDO = 500


class History:
    """Undo and redo of :class:`.model.EditorModel` (it holds ``_undo``, ``_redo``, ``_serial``,
    ``_group`` and ``version``)."""

    def undo(self) -> bool:
        """Undo the last edit; False when there is none. EditError (nothing changed) where the
        earlier document no longer loads (a mesh file it names was removed meanwhile)."""
        return self._step(self._undo, self._redo, "old")

    def redo(self) -> bool:
        """Redo the last undone edit; False when there is none (EditError as :meth:`undo`)."""
        return self._step(self._redo, self._undo, "new")

    def _step(self, source: list, target: list, side: str) -> bool:
        """Restore the ``side`` document of the last entry of ``source`` and move it to ``target``
        (after the restore, so a refused one stays where it was)."""
        if not source:
            return False
        self._revert(source[-1], side)
        target.append(source.pop())
        self._group = None
        self.version += 1
        return True

    def _top_serial(self) -> int:
        return self._undo[-1]["serial"] if self._undo else 0

    def _push(self, entry: dict) -> None:
        self._serial += 1
        entry["serial"] = self._serial
        self._undo.append(entry)
        del self._undo[:-MAX_UNDO]
        self._redo.clear()
        self.version += 1

    def _revert(self, entry: dict, side: str) -> None:
        kind = entry["kind"]
        if kind == "values":
            i = 0 if side == "old" else 1
            self._store_values({k: v[i] for k, v in entry["changes"].items()})
        elif kind == "lights":
            self._set_lights_doc(entry[side])
        else:
            doc = entry[side]
            with deep_tree():
                try:
                    scene = scene_from_dict(doc, base=self.folder, allow_paths=self.allow_paths)
                except SceneError as e:
                    raise EditError(str(e), None) from None
                self._install(doc, scene, entry[f"{side}_structure"])
            self.selection = self._valid_selection(entry[f"{side}_selection"])

    def _record_values(self, changes: dict, group) -> None:
        top = self._undo[-1] if self._undo else None
        if (group is not None and top is not None and top["kind"] == "values" and not self._redo
                and self._group == group and top.get("group") == group):
            # One slider drag, one undo step: keep the first old values, take the new ones.
            for k, (old, new) in changes.items():
                top["changes"][k] = (top["changes"][k][0] if k in top["changes"] else old, new)
            self._serial += 1
            top["serial"] = self._serial  # (its content changed: a save of the earlier drag state is stale)
            self.version += 1
            return
        self._push({"kind": "values", "changes": dict(changes), "group": group})
