"""The editor server's messages: checks of the fields of browser messages (untrusted input:
type, size and range before use) and the JSON text sent back."""

from __future__ import annotations

import dataclasses
import json
import math

#: Largest websocket text message accepted (a whole scene fits many times over).
MAX_MESSAGE = 1 << 20


class MessageError(ValueError):
    """A browser message that was refused; ``key`` names the field it is about."""

    def __init__(self, key: str | None, message: str):
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key



def _number(msg: dict, key: str, lo: float | None = None, hi: float | None = None, default=None,
            integer: bool = False, open_lo: bool = False) -> float:
    v = msg.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
        raise MessageError(key, f"expected {'an integer' if integer else 'a number'}, got {_show(v)}")
    v = float(v)
    if not math.isfinite(v):
        raise MessageError(key, f"must be finite, got {v}")
    if lo is not None and (v <= lo if open_lo else v < lo):
        raise MessageError(key, f"must be {'>' if open_lo else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise MessageError(key, f"must be <= {hi:g}, got {v:g}")
    return int(v) if integer else v


def _vec3(msg: dict, key: str) -> list[float]:
    v = msg.get(key)
    if not isinstance(v, list) or len(v) != 3:
        raise MessageError(key, f"expected a list of 3 numbers, got {_show(v)}")
    return [_number({key: x}, key) for x in v]


def _show(v) -> str:
    text = repr(v) if not isinstance(v, (list, dict, str)) else json.dumps(v)[:40]
    return text if len(text) <= 40 else text[:37] + "..."


def _frame_header(frame) -> dict:
    if dataclasses.is_dataclass(frame):
        d = {f.name: getattr(frame, f.name) for f in dataclasses.fields(frame) if f.name != "jpeg"}
    else:
        d = {k: v for k, v in vars(frame).items() if k != "jpeg"}
    return {k: v for k, v in d.items() if isinstance(v, (int, float, str, bool, type(None)))}


def _dumps(msg) -> str:
    """JSON text the page can parse: NaN and infinities (a diverging fit's loss) become null."""
    try:
        return json.dumps(msg, allow_nan=False)
    except (ValueError, TypeError):
        return json.dumps(_json_ready(msg), allow_nan=False)


def _json_ready(obj, depth: int = 0):
    import numpy as np

    if depth > 20:
        return None
    if isinstance(obj, dict):
        return {str(k): _json_ready(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v, depth + 1) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_ready(obj.tolist(), depth + 1)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(float(obj)) else None
    if isinstance(obj, (np.integer, int, bool, str)) or obj is None:
        return obj.item() if isinstance(obj, np.generic) else obj
    return str(obj)
