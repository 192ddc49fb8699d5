"""The editor model's files: Save, Save as, the autosave sidecar and the recovery offer (a part
of :class:`.model.EditorModel`)."""

from __future__ import annotations

import datetime
import json
import os
import stat

from ..fileio import write_atomic
from ..program.nodes import deep_tree
from ..scene import SceneError, save_scene, scene_from_dict, scene_to_dict
from ..scene_checks import json_kind
from .document import MAX_FILE_NAME_CHARS, EditError, _copy, _index

#: Largest sidecar file read back for recovery.
MAX_SIDECAR_BYTES = 64 * 1024 * 1024


class Files:
    """Save, Save as, autosave and recovery of :class:`.model.EditorModel` (it holds ``path``,
    ``folder``, ``_saved_serial``, ``_autosaved_version``, ``_wrote_sidecar`` and ``_pending``)."""

    @property
    def sidecar_path(self) -> str | None:
        """``folder/.<name>.autosave.json``: where unsaved work is kept (None without a file)."""
        if self.path is None:
            return None
        return os.path.join(self.folder, f".{os.path.basename(self.path)}.autosave.json")

    def save(self, name: str | None = None) -> str:
        """Write the scene atomically (:func:`sdfcsg.save_scene`); returns the path.

        ``name``: "Save as", a bare file name ending ``.json`` in :attr:`folder` (no folders,
        no ``..``, not hidden, not a symbolic link leading out of the folder, not another
        existing file): otherwise :class:`EditError` with ``key="name"``. Clears ``dirty`` and
        removes the autosave sidecar.
        """
        if name is None:
            if self.path is None:
                raise EditError("name: this scene has no file yet; give a file name (Save as)", "name")
            target = self.path
        else:
            target = self._save_as_target(name)
        try:
            scene = scene_from_dict(self._doc, base=self.folder, allow_paths=self.allow_paths)
            save_scene(scene, target)
        except (OSError, SceneError) as e:
            msg = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            raise EditError(f"name: cannot save {os.path.basename(target)}: {msg}", "name") from None
        old_sidecar = self.sidecar_path
        self.path = target
        self._saved_serial = self._top_serial()
        with deep_tree(self._scene.body):
            self._file_doc = _copy(self._doc)
        for sp in {old_sidecar, self.sidecar_path} - {None}:
            self._remove_sidecar(sp)
        self._autosaved_version = None
        return target

    def autosave(self) -> str | None:
        """Write the sidecar (atomically) when the document is dirty and changed since the
        last autosave; returns its path, or None when nothing was written. A clean document's
        sidecar written by this model is removed. Write errors are kept in ``autosave_error``."""
        sp = self.sidecar_path
        if sp is None:
            return None
        if not self.dirty:
            if self._wrote_sidecar:
                self._remove_sidecar(sp)
            return None
        if self._autosaved_version == self.version:
            return None
        if os.path.islink(sp):  # never write through a link someone put in our sidecar's place
            self.autosave_error = f"{os.path.basename(sp)}: is a symbolic link; not written"
            return None
        try:
            with deep_tree(self._scene.body):
                text = json.dumps(self._doc) + "\n"
            write_atomic(sp, text)
        except OSError as e:
            self.autosave_error = f"{os.path.basename(sp)}: {e.strerror or e}"
            return None
        self.autosave_error = None
        self._autosaved_version = self.version
        self._wrote_sidecar = True
        return sp

    def recovery(self) -> dict | None:
        """``{"sidecar": name, "saved": ISO time}`` when a sidecar found on opening differs
        from the file (restore it with the ``restore`` op, or ``discard_recovery``)."""
        if self._pending is None:
            return None
        return {"sidecar": self._pending["sidecar"], "saved": self._pending["saved"]}

    def _op_restore(self, op):
        if self._pending is None:
            raise EditError("restore: there is no autosaved work to restore", "op")
        pending = self._pending
        out = self._commit(pending["doc"], None, None)  # (the loader does not change it)
        self._pending = None
        return out

    def _op_discard_recovery(self, op):
        if self._pending is not None and not self._wrote_sidecar and self.sidecar_path:
            self._remove_sidecar(self.sidecar_path)
        self._pending = None
        return {"structural": False}

    def _save_as_target(self, name) -> str:
        if not isinstance(name, str):
            raise EditError(f"name: expected a file name, got {json_kind(name)}", "name")
        bad = None
        if not name or len(name) > MAX_FILE_NAME_CHARS:
            bad = f"expected a file name of 1 to {MAX_FILE_NAME_CHARS} characters"
        elif "/" in name or "\\" in name or (os.altsep and os.altsep in name) or "\0" in name:
            bad = "a bare file name is needed (Save as writes into the scene's folder only)"
        elif name.startswith("."):
            bad = "hidden names (starting with '.') are not allowed"
        elif not name.endswith(".json"):
            bad = "the file name must end with .json"
        elif any(ord(c) < 32 for c in name):
            bad = "control characters are not allowed"
        if bad:
            raise EditError(f"name: {bad}, got {name[:80]!r}", "name")
        target = os.path.join(self.folder, name)
        folder = os.path.realpath(self.folder)
        real = os.path.realpath(target)
        current = self.path is not None and os.path.realpath(self.path) == real
        if not current and not real.startswith(folder.rstrip(os.sep) + os.sep):
            raise EditError(f"name: {name!r} is a link leading out of the scene's folder", "name")
        if os.path.lexists(target):
            if os.path.isdir(real):
                raise EditError(f"name: {name!r} is a folder", "name")
            if not current and os.path.exists(real):
                raise EditError(f"name: {name!r} exists already; choose another name", "name")
        return target

    def _remove_sidecar(self, sp: str) -> None:
        try:
            st = os.lstat(sp)
            if stat.S_ISREG(st.st_mode):
                os.unlink(sp)
        except OSError:
            pass
        if sp == self.sidecar_path:
            self._wrote_sidecar = False

    def _read_sidecar(self) -> dict | None:
        """The recovery offer: a sidecar (from an earlier session) that differs from the file."""
        self.recovery_error = None
        sp = self.sidecar_path
        if sp is None:
            return None
        try:
            st = os.lstat(sp)
        except OSError:
            return None
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_SIDECAR_BYTES:
            self.recovery_error = f"{os.path.basename(sp)}: not a regular file of at most {MAX_SIDECAR_BYTES} bytes"
            return None
        try:
            # O_NOFOLLOW: a link put there after the lstat above is not followed either.
            fd = os.open(sp, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
            with os.fdopen(fd, "rb") as f:
                raw = f.read(MAX_SIDECAR_BYTES + 1)
            with deep_tree():
                data = json.loads(raw.decode("utf-8"))
                scene = scene_from_dict(data, base=self.folder, allow_paths=self.allow_paths)
                doc = scene_to_dict(scene, base=self.folder)
                _index(doc, scene.body)
                same = doc == self._doc
        except (OSError, ValueError, TypeError, RecursionError) as e:
            self.recovery_error = f"{os.path.basename(sp)}: {e}"[:500]
            return None
        if same:
            return None
        saved = datetime.datetime.fromtimestamp(st.st_mtime, datetime.timezone.utc).isoformat(timespec="seconds")
        return {"doc": doc, "sidecar": os.path.basename(sp), "saved": saved}
