"""The editor model's parameter and light edits: the ``set``, ``set_values`` and ``lights`` ops
(a part of :class:`.model.EditorModel`)."""

from __future__ import annotations

from ..program.nodes import check_scalar, check_vec3
from ..render import DEFAULT_LIGHTS
from ..scene import SceneError
from ..scene_checks import check_lights, json_kind
from .document import MAX_KEY_CHARS, MAX_VALUES, EditError, _copy, _number_or_vec, _param_key, _plain, _spectrum_value


class ValueEdits:
    """Parameter values go through the shadow body's ``_set_params``; lights through the scene
    loader's ``check_lights``."""

    def _check_values(self, values: dict) -> dict:
        """Keys and value shapes checked (before the nodes' own checks)."""
        out = {}
        for key, value in values.items():
            if not isinstance(key, str) or len(key) > MAX_KEY_CHARS:
                raise EditError(f"key: expected a parameter key, got {repr(key)[:80]}", "key")
            prefix, _, pname = key.rpartition(".")
            node = self._nodes.get(prefix)
            if node is None or pname not in node.own_params():
                raise EditError(f"{key}: no such parameter", key)
            out[key] = _number_or_vec(value, key)
        return out

    def _store_values(self, values: dict) -> dict:
        """Set parameters through the shadow body (all or none); returns {key: (old, new)} of
        the values that changed."""
        try:
            self._scene.body._set_params(values)
        except (ValueError, TypeError, OverflowError, KeyError) as e:
            msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            key = _param_key(msg)
            raise EditError(msg, key if key in self._values else next(iter(values), None)) from None
        changes = {}
        for key in values:
            prefix, _, pname = key.rpartition(".")
            node = self._nodes[prefix]
            new = _plain(node.value(pname))
            old = self._values[key]
            if new == old:
                continue
            changes[key] = (old, new)
            self._values[key] = new
            for d in self._occ[id(node)]:
                d[pname] = new if isinstance(new, float) else list(new)
        return changes

    def _op_set(self, op):
        key = op.get("key")
        if not isinstance(key, str):
            raise EditError(f"key: expected a parameter key, got {json_kind(key)}", "key")
        values = self._check_values({key: op.get("value")})
        changes = self._store_values(values)
        if changes:
            self._record_values(changes, op.get("group"))
        return {"structural": False}

    def _op_set_values(self, op):
        values = op.get("values")
        if not isinstance(values, dict):
            raise EditError(f"values: expected an object of key -> value, got {json_kind(values)}", "values")
        if len(values) > MAX_VALUES:
            raise EditError(f"values: {len(values)} entries, more than {MAX_VALUES}", "values")
        changes = self._store_values(self._check_values(values))
        if changes:
            self._record_values(changes, None)
        return {"structural": False}

    def _lights_list(self) -> list:
        lights = self._doc.get("lights")
        return _copy(lights) if lights is not None else _copy([dict(x) for x in DEFAULT_LIGHTS])

    def _lights_state(self) -> dict:
        env, direction, irr = None, None, None
        for light in self._lights_list():
            if light["type"] == "constant" and env is None:
                env = _spectrum_value(light.get("radiance", 1.0))
            elif light["type"] == "directional" and direction is None:
                direction = [float(x) for x in light.get("direction", [0.0, 0.0, 1.0])]
                irr = _spectrum_value(light.get("irradiance", 1.0))
        return {"env": 0.0 if env is None else env, "direction": direction or [0.0, 0.0, -1.0],
                "irradiance": 0.0 if irr is None else irr}

    def _set_lights_doc(self, lights) -> None:
        if lights is None:
            self._doc.pop("lights", None)
        else:
            self._doc["lights"] = _copy(lights)

    def _op_lights(self, op):
        checked = {}
        for field, rules in (("env", {"nonnegative": True}), ("irradiance", {"nonnegative": True})):
            if field in op:
                checked[field] = self._checked(check_scalar, op[field], field, **rules)
        if "direction" in op:
            v = _number_or_vec(op["direction"], "direction")
            checked["direction"] = self._checked(check_vec3, v, "direction", nonzero=True).tolist()
        if not checked:
            return {"structural": False}
        lights = self._lights_list()
        types = [x["type"] for x in lights]
        if "env" in checked:
            if "constant" not in types:
                lights.insert(0, {"type": "constant", "radiance": 0.0})
                types.insert(0, "constant")
            lights[types.index("constant")]["radiance"] = checked["env"]
        if "direction" in checked or "irradiance" in checked:
            if "directional" not in types:
                lights.append({"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": 0.0})
                types.append("directional")
            light = lights[types.index("directional")]
            if "direction" in checked:
                light["direction"] = checked["direction"]
            if "irradiance" in checked:
                light["irradiance"] = checked["irradiance"]
        try:
            lights = check_lights(lights, "lights")
        except SceneError as e:
            raise EditError(str(e), "lights") from None
        old = _copy(self._doc["lights"]) if "lights" in self._doc else None
        if old == lights:
            return {"structural": False}
        self._set_lights_doc(lights)
        self._push({"kind": "lights", "old": old, "new": _copy(lights)})
        return {"structural": False}

    @staticmethod
    def _checked(fn, value, field, **rules):
        try:
            return fn(value, field, **rules)
        except (ValueError, TypeError, OverflowError) as e:
            raise EditError(str(e), field) from None
