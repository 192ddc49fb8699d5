"""The viewer's scenes: submitted documents and cameras applied on the worker thread (a part of
:class:`.viewer.Viewer`). While the structure, background and extra shapes stay the same and the
lights differ only in intensities or the directional light's direction, changed parameter values
are set on the shown body and the lights written through ``mi.traverse``, as the camera always
is; otherwise a new scene is loaded, or a kept one shown again (see :data:`SHELF`)."""

from __future__ import annotations

import json

import numpy as np

from .checks import _camera_dict
from .frames import REFINE_SPP, pass_counts

#: Loaded scenes kept besides the shown one (by structure, lights, AOV and size): an undo of a
#: structural edit or a switch back to an AOV shows a kept scene again without a new load.
SHELF = 3


class SceneLoading:
    """Applying documents, cameras, AOVs and sizes, for :class:`.viewer.Viewer`."""

    def _take(self):
        """Pending changes, taken from the shared state."""
        with self._cond:
            doc, cam = self._pending_doc, self._pending_camera
            self._pending_doc = self._pending_camera = None
            want = (self._aov, self._res)
        return doc, cam, want

    def _apply(self):
        """Apply the pending changes without rendering: ``(changed, compiled, error)``."""
        doc, cam, want = self._take()
        self._took = doc is not None or cam is not None
        changed = compiled = False
        error = None
        new_scene = None
        if doc is not None:
            d, version, structure, values, inputs = doc
            try:
                new_scene, changed = self._apply_doc(d, version, structure, values)
                if new_scene is None:
                    self._last_doc = doc
            except Exception as e:  # a refused document: the shown one stays
                error = e
                self._set_error(e, version)
            self._inputs = max(self._inputs, inputs)
        if cam is not None:
            self._inputs = max(self._inputs, cam[2])
            changed = True
            if new_scene is None and self._params is not None and self._loaded == want:
                self._write_camera(cam[0])
        reload = new_scene is not None or (self._scene is not None and self._loaded != want
                                           and want != self._refused)
        if reload:
            try:
                compiled = self._load(new_scene or self._scene, want)
                changed = True
                self._refused = None
                if new_scene is not None:
                    self._last_doc = doc
                    self._set_error(None, None)
            except Exception as e:  # the shown scene stays; this size/AOV is not tried again
                error = e
                self._pending_scene = None
                self._set_error(e, None if doc is None else doc[1])
                if new_scene is None:
                    self._refused = want
                elif cam is not None and self._params is not None and self._loaded == want:
                    self._write_camera(cam[0])  # (the shown scene, at the new camera)
        elif doc is not None and error is None:
            self._set_error(None, None)
        if changed:
            self._failed = False
        return changed, compiled, error

    def _apply_doc(self, doc, version, structure, values):
        """Set the document: ``(None, whether a value changed)`` after setting the changed values
        on the shown body, or ``(a new sdfcsg.Scene to load, True)`` where its structure or its
        lights differ."""
        from ..scene import scene_from_dict
        from ..scene_checks import check_lights

        outside = json.dumps({k: doc.get(k) for k in ("background", "shapes")}, sort_keys=True)
        lights = doc.get("lights")
        if self._scene is not None and structure == self._structure and outside == self._outside:
            writes = {} if lights == self._lights else _light_writes(self._lights, lights, self._params)
            if writes is not None:
                checked = check_lights(lights, "lights") if writes else None  # (raises before any change)
                changed = {k: v for k, v in values.items() if self._values.get(k) != v}
                if changed:
                    try:
                        self._scene.body.set_params(changed)
                    except KeyError:  # the keys are another structure's after all: build it
                        changed = None
                if changed is not None:
                    if writes:
                        for k, v in writes.items():
                            self._params[k] = v
                        self._params.update()
                        self._scene.lights, self._lights = checked, json.loads(json.dumps(lights))
                    self._values.update(changed)
                    self._version = version
                    return None, bool(changed) or bool(writes)
        scene = scene_from_dict(doc, self.base, self.allow_paths)
        with self._cond:
            if self._camera is None:
                self._camera = (scene.camera.to_dict() if scene.camera is not None else _camera_dict({}))
        self._pending_scene = (scene, version, structure, outside, values, json.loads(json.dumps(lights)))
        return scene, True

    _STATE = ("_scene", "_structure", "_outside", "_lights", "_values", "_mi_scene", "_view", "_params",
              "_loaded", "_pass_spp", "_passes", "_warm_key")

    @staticmethod
    def _shelf_key(structure, outside, lights, loaded):
        return structure, outside, json.dumps(lights, sort_keys=True), loaded

    def _load(self, scene, want) -> bool:
        """Show ``scene`` (a new one from :meth:`_apply_doc` or the shown one at a new AOV or
        size) with the current camera: a kept scene of the same structure, lights, AOV and size
        with the new values (returns False), else a new load (True). The shown scene stays until
        this succeeded."""
        new_doc = scene is not self._scene
        if not new_doc:
            target = (self._structure, self._outside, self._lights, dict(self._values))
        else:
            _, _, structure, outside, values, lights = self._pending_scene
            target = (structure, outside, lights, dict(values))
        key = self._shelf_key(*target[:3], want)
        kept = self._shelf.get(key)
        # The same body at another AOV or size: its values are the shown ones.
        shared = not new_doc and kept is not None and kept["_scene"] is self._scene
        if kept is not None and (shared or target[3]):
            del self._shelf[key]
            old = {k: getattr(self, k) for k in self._STATE}
            try:
                for k, v in kept.items():
                    setattr(self, k, v)
                if shared:
                    self._values = old["_values"]
                else:  # (all of them: which changed since it was shown is not known)
                    self._scene.body.set_params(target[3])
                    self._values = dict(target[3])
                with self._cond:
                    cam = dict(self._camera)
                self._write_camera(cam)
            except Exception:
                for k, v in old.items():
                    setattr(self, k, v)
                self._shelve(kept)
                raise
            self._shelve(old)  # (the shown one)
            if self._view.ready is not None:  # (a no-op for a key already warm)
                self._warm_wanted = key
            if new_doc:
                self._version = self._pending_scene[1]
            self._pending_scene = None
            with self._cond:
                self._loaded = want
            return False
        self._fresh_load(scene, want)
        return True

    def _shelve(self, state: dict) -> None:
        """Keep a loaded scene's state on the shelf (the oldest beyond :data:`SHELF` is dropped)."""
        if state["_mi_scene"] is None:
            return
        key = self._shelf_key(state["_structure"], state["_outside"], state["_lights"], state["_loaded"])
        self._shelf[key] = state
        self._shelf.move_to_end(key)
        while len(self._shelf) > SHELF:
            self._shelf.popitem(last=False)

    def _fresh_load(self, scene, want) -> None:
        from ..camera import Camera
        from ..incremental import EditView
        from ..program.nodes import PARAMS_LOCK
        from ..render import load_dict, mitsuba, scene_dict

        mi = mitsuba()
        aov, res = want
        with self._cond:
            cam = Camera(**self._camera)
        self._set_status(compiling=True)  # (the kernels compile at the first frame)
        try:
            integ = _integrator(aov)
            with self._deep(scene.body), PARAMS_LOCK:  # (loads change the registry that frozen calls check)
                ms = load_dict(scene_dict(scene, camera=cam, resolution=res, spp=1, aov=aov, integrator=integ))
            view = EditView(ms)
            params = mi.traverse(ms)
        except Exception:
            self._set_status(compiling=False)
            raise
        self._shelve({k: getattr(self, k) for k in self._STATE})
        if scene is not self._scene:
            _, version, structure, outside, values, lights = self._pending_scene
            self._scene, self._structure, self._outside, self._version = scene, structure, outside, version
            self._lights = lights
            self._values = dict(values)
        self._pending_scene = None
        self._mi_scene, self._view, self._params = ms, view, params
        self._pass_spp, self._passes = REFINE_SPP, set()
        with self._cond:
            self._loaded = want
        if self.warmup is not None:
            key = self._shelf_key(self._structure, self._outside, self._lights, want)
            view.ready = lambda body, key=key: self.warmup.ready(key)
            self._warm_wanted = self._warm_key = key

    def _request_warmup(self) -> None:
        """Send the shown scene, at its current values, to the warm-up helper (if it is the one
        loaded last and its body is small enough for the inlined kernels)."""
        from ..integrators.frame import EvaluatorPolicy
        from ..program.atoms import atom_count
        from ..program.nodes import PARAMS_LOCK
        from .warmup import job

        key, self._warm_wanted = self._warm_wanted, None
        aov, res = self._loaded
        if self._shelf_key(self._structure, self._outside, self._lights, self._loaded) != key:
            return
        body = self._scene.body
        n, most = atom_count(body), EvaluatorPolicy.TAPE_ATOMS
        if n > most:
            self.warmup.skip(key, f"{n} primitives (more than {most}): the frames stay on the tape")
            return
        with self._cond:
            cam = dict(self._camera)
        with self._deep(body), PARAMS_LOCK:  # the values sent are those the literals are pinned from
            self._mi_scene.integrator().pin_inlined(self._mi_scene)
            j = job(self._scene, base=self.base, allow_paths=self.allow_paths, camera=cam, resolution=res, aov=aov,
                    integrator=_integrator(aov), passes=pass_counts(self.max_spp))
        self.warmup.submit(key, j)

    def _write_camera(self, cam: dict) -> None:
        """The camera through ``mi.traverse`` of the loaded sensor (no reload)."""
        from ..camera import Camera
        from ..render import scene_bounds

        c = Camera(**cam)
        p = self._params
        p["sensor.to_world"] = c.look_at()
        p["sensor.x_fov"] = c.fov
        near, far = c.clip_range(*scene_bounds(self._scene.body, {}))
        p["sensor.near_clip"] = near
        p["sensor.far_clip"] = far
        p.update()


def _integrator(aov):
    """The integrator properties of a scene loaded for ``aov``."""
    return {"shading": False} if aov in ("depth", "mask") else None


def _light_colour(v):
    """An emitter's radiance/irradiance in a document (a number, ``[r, g, b]`` or an ``rgb``
    dict) as 3 floats, or None for other forms (a texture: reload)."""
    if isinstance(v, dict):
        if set(v) != {"type", "value"} or v["type"] != "rgb":
            return None
        v = v["value"]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return [float(v)] * 3
    if isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v):
        return [float(c) for c in v]
    return None


def _light_writes(old, new, params):
    """``{mi.traverse key: value}`` that turn the loaded lights ``old`` into ``new`` (the same
    lights with other intensities or directions), or None where the scene must be reloaded."""
    import mitsuba as mi

    if not isinstance(old, list) or not isinstance(new, list) or len(old) != len(new) or params is None:
        return None
    writes = {}
    for i, (a, b) in enumerate(zip(old, new)):
        if a == b:
            continue
        if not isinstance(b, dict) or set(a) != set(b) or a.get("type") != b.get("type") or a.get("id") != b.get("id"):
            return None
        lid = a.get("id", f"light{i}")
        for k in a:
            if a[k] == b[k]:
                continue
            if k in ("radiance", "irradiance", "intensity"):
                c = _light_colour(b[k])
                if c is None or _light_colour(a[k]) is None:
                    return None
                writes[f"{lid}.{k}.value"] = c
            elif k == "direction" and a["type"] == "directional":
                d = np.asarray(b[k], dtype=np.float64) if isinstance(b[k], list) and len(b[k]) == 3 else None
                if d is None or not np.all(np.isfinite(d)) or not np.linalg.norm(d) > 0:
                    return None  # (the reload's checks name the problem)
                up = [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 * np.linalg.norm(d) else [0.0, 1.0, 0.0]
                writes[f"{lid}.to_world"] = mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=d.tolist(), up=up)
            else:
                return None
    if any(k not in params for k in writes):
        return None
    return writes
