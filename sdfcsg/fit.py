"""Fitting primitive parameters to target images by differentiable sphere tracing.

>>> result = fit(body, targets=[(cam1, img1), (cam2, "view2.png")], params=["ball.radius", "hole.center"],
...              iterations=200, lr=0.02, loss="l2")
>>> result.params["ball.radius"], result.history[-1]
>>> result.save_report("fit/")

Each target view is a Mitsuba scene loaded once; all views share one copy of the body, whose
chosen parameters are Adam (``dr.opt.Adam``) variables written into the scenes with
``SceneParameters.update`` every step, so the kernels are compiled once and reused. Gradients
come from ``mi.render`` (the ``sdfcsg`` integrator: implicit-step hit points plus the soft
silhouette term of :mod:`sdfcsg.tracer.visibility`).
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

import drjit as dr
import numpy as np

from .camera import Camera
from .program.nodes import Node, to_numpy
from .scene import Scene, load_scene, save_scene

#: Loss names; "mask" is an alias of "silhouette".
LOSSES = ("l1", "l2", "silhouette", "mask")
#: Smallest value a positive parameter is clamped to after a step.
MIN_POSITIVE = 1e-3
#: Cross-constraints are kept strict by this relative margin (torus minor < major, ...).
STRICT_MARGIN = 1e-3


class FitError(RuntimeError):
    """A fit that cannot go on: a non-finite loss or gradient (message names iteration and parameter)."""


@dataclass
class _View:
    camera: Camera
    target: np.ndarray  # (H, W, C) linear
    weight: np.ndarray | None  # (H, W) per-pixel weights
    scene: Any = None  # loaded Mitsuba scene
    sp: Any = None  # its SceneParameters
    target_t: Any = None  # Dr.Jit tensors of target and weight
    weight_t: Any = None

    @property
    def resolution(self):
        return self.target.shape[1], self.target.shape[0]


@dataclass
class FitResult:
    """Outcome of :func:`fit`.

    ``params``: fitted values by dotted key (floats, or lists for vectors); ``initial``: the
    starting values; ``history``: loss per iteration; ``body``: the fitted body (a copy, the input
    is untouched); ``converged``: whether the early stop fired; ``iterations``: steps taken.
    """

    params: dict[str, Any]
    initial: dict[str, Any]
    history: list[float]
    body: Node
    converged: bool
    iterations: int
    loss: str
    scene: Scene
    spp: int
    seed: int
    views: list = field(default_factory=list, repr=False)
    before: list = field(default_factory=list, repr=False)
    after: list = field(default_factory=list, repr=False)

    def save_report(self, folder) -> list[str]:
        """Write ``loss.png`` (loss curve), ``view<i>_{before,target,after}.png`` and ``report.json``.

        Returns the written paths.
        """
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from .render import save_image

        folder = os.fspath(folder)
        os.makedirs(folder, exist_ok=True)
        written = []
        fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
        h = np.asarray(self.history, dtype=np.float64)
        ax.plot(np.arange(len(h)), h, lw=1.5)
        if len(h) and np.all(h > 0):
            ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(f"{self.loss} loss")
        ax.set_title("sdfcsg fit")
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        path = os.path.join(folder, "loss.png")
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
        mask = self.loss in ("silhouette", "mask")
        for i, view in enumerate(self.views):
            for name, img in (("before", self.before[i]), ("target", view.target), ("after", self.after[i])):
                path = os.path.join(folder, f"view{i}_{name}.png")
                save_image(path, img, srgb=not mask)
                written.append(path)
        path = os.path.join(folder, "report.json")
        with open(path, "w", encoding="utf-8") as f:
            json.dump({"loss": self.loss, "iterations": self.iterations, "converged": self.converged,
                       "initial": self.initial, "fitted": self.params, "history": self.history,
                       "spp": self.spp, "seed": self.seed}, f, indent=2)
        written.append(path)
        return written


# ---------------------------------------------------------------------------------------------
# Argument checks
# ---------------------------------------------------------------------------------------------

def _check_args(iterations, lr, loss, tol, patience):
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ValueError(f"iterations: expected a positive integer, got {iterations!r}")
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not math.isfinite(lr) or lr <= 0:
        raise ValueError(f"lr: expected a finite number > 0, got {lr!r}")
    if loss not in LOSSES:
        raise ValueError(f"loss: unknown loss {loss!r} (expected one of {', '.join(LOSSES)})")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol >= 0:
        raise ValueError(f"tol: expected a number >= 0, got {tol!r}")
    if isinstance(patience, bool) or not isinstance(patience, (int, np.integer)) or patience < 1:
        raise ValueError(f"patience: expected a positive integer, got {patience!r}")


def _as_target_image(img, i, mask_loss: bool) -> np.ndarray:
    """A target as linear float32 (H, W, C). 8/16-bit integer arrays are what image files hold:
    decoded as sRGB as :func:`sdfcsg.load_image` does (a mask: scaled to [0, 1], not decoded)."""
    from .render import load_image, srgb_decode

    if isinstance(img, (str, os.PathLike)):
        img = load_image(img, srgb=False if mask_loss else None)
    a = np.asarray(img)
    if a.dtype in (np.uint8, np.uint16):
        a = a.astype(np.float32) / float(np.iinfo(a.dtype).max)
        if not mask_loss:
            a = srgb_decode(a)
    elif a.dtype.kind in "iu":
        raise ValueError(f"targets[{i}]: an image of {a.dtype} integers is ambiguous: pass linear floats, or "
                         "uint8/uint16 values (decoded as sRGB, as image files are)")
    elif a.dtype.kind not in "fb":
        raise ValueError(f"targets[{i}]: expected an image array of numbers or a file path, got an array of "
                         f"{a.dtype} ({type(img).__name__})")
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0 or a.shape[2] not in (1, 3, 4):
        raise ValueError(f"targets[{i}]: expected an (H, W), (H, W, 1|3|4) image, got shape {a.shape}")
    if mask_loss:  # one channel: a grey mask as it is, an RGB(A) one averaged over RGB
        return np.ascontiguousarray(a if a.shape[2] == 1 else a[..., :3].mean(axis=2, keepdims=True))
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    return np.ascontiguousarray(a[..., :3])


def _as_weight(w, i, shape) -> np.ndarray | None:
    if w is None:
        return None
    from .render import load_image

    if isinstance(w, (str, os.PathLike)):
        w = load_image(w, srgb=False)
    a = np.asarray(w)
    if a.dtype.kind not in "fiub":
        raise ValueError(f"targets[{i}]: mask: expected an array of numbers or a file path, got {a.dtype}")
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 3:
        a = a[..., 0]
    if a.shape != shape[:2]:
        raise ValueError(f"targets[{i}]: mask shape {a.shape} does not match the image {shape[:2]}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"targets[{i}]: mask weights must be finite and >= 0")
    return a


def _finite_target(img: np.ndarray, weight, i) -> np.ndarray:
    """The target with non-finite values in zero-weight pixels set to 0 (they do not count);
    elsewhere they are an error naming the target (a loss of NaN would blame a parameter)."""
    bad = ~np.isfinite(img)
    if not bad.any():
        return img
    counted = bad & (weight[..., None] > 0) if weight is not None else bad
    if counted.any():
        y, x, _ = np.argwhere(counted)[0]
        raise ValueError(f"targets[{i}]: the image has {int(counted.any(axis=2).sum())} pixel(s) with non-finite "
                         f"values (first at row {y}, column {x}: {img[y, x].tolist()}); give them zero weight "
                         "in a mask or fix the image")
    return np.where(bad, np.float32(0), img)


def _views(targets, scene: Scene, mask_loss: bool) -> list[_View]:
    if isinstance(targets, (np.ndarray, str, os.PathLike)) or not hasattr(targets, "__len__") or not len(targets):
        raise ValueError("targets: expected a non-empty list of (camera, image[, mask]) tuples")
    views = []
    for i, t in enumerate(targets):
        if not isinstance(t, (tuple, list)):
            t = (None, t)  # a bare image: the scene's camera
        if len(t) not in (2, 3):
            raise ValueError(f"targets[{i}]: expected (camera, image) or (camera, image, mask)")
        cam = t[0] if t[0] is not None else scene.camera
        if not isinstance(cam, Camera):
            raise ValueError(f"targets[{i}]: needs a camera (an sdfcsg.Camera; the scene has none)")
        img = _as_target_image(t[1], i, mask_loss)
        weight = _as_weight(t[2] if len(t) == 3 else None, i, img.shape)
        views.append(_View(cam, _finite_target(img, weight, i), weight))
    return views


def _resolve_keys(body: Node, params) -> list[str]:
    if isinstance(params, str):
        params = [params]
    if not isinstance(params, (list, tuple, set, frozenset)) or not all(isinstance(k, str) for k in params):
        raise TypeError(f"params: expected a parameter key or a list of keys (strings like 'ball.radius'), "
                        f"got {params!r}")
    if not params:
        raise ValueError("params: expected at least one parameter key")
    have = body.params()
    keys = []
    for k in params:
        if k not in have:
            raise KeyError(f"params: {k!r}: no such parameter (have {sorted(have)})")
        if k not in keys:
            keys.append(k)
    return keys


# ---------------------------------------------------------------------------------------------
# Constraints
# ---------------------------------------------------------------------------------------------

def _clamp_simple(node: Node, pname: str, v):
    rules = node.constraints.get(pname, {})
    if rules.get("positive"):
        v = dr.maximum(v, MIN_POSITIVE)
    if rules.get("nonnegative"):
        v = dr.maximum(v, 0.0)
    if rules.get("unit_interval"):
        v = dr.clip(v, 0.0, 1.0)
    return v


def _clamp_cross(node: Node, pname: str, v, get):
    """Keep cross-parameter rules valid; ``get(name)`` is the other parameter's new value."""
    t, m = node.type_name, 1 - STRICT_MARGIN
    if t == "torus" and pname == "minor_radius":
        return dr.minimum(v, m * get("major_radius"))
    if t == "torus" and pname == "major_radius" and not get.fitted("minor_radius"):
        return dr.maximum(v, get("minor_radius") / m)
    if t == "rounded_box" and pname == "radius":
        size = get("size")
        return dr.minimum(v, m * 0.5 * dr.minimum(dr.minimum(size.x, size.y), size.z))
    if t == "rounded_box" and pname == "size" and not get.fitted("radius"):
        return dr.maximum(v, 2.0 * get("radius") / m)
    return v


class _Getter:
    """Parameter values of one node: the new (clamped) value when fitted, else the current one."""

    def __init__(self, node, prefix, values):
        self.node, self.prefix, self.values = node, prefix, values

    def fitted(self, name):
        return f"{self.prefix}.{name}" in self.values

    def __call__(self, name):
        return dr.detach(self.values.get(f"{self.prefix}.{name}", self.node._params[name]))


def clamp_params(body: Node, values: dict[str, Any]) -> dict[str, Any]:
    """``values`` (key -> Dr.Jit variable) moved back inside the parameter constraints.

    Positive parameters stay >= :data:`MIN_POSITIVE`, non-negative ones >= 0, albedos in [0, 1];
    torus ``minor_radius < major_radius`` and rounded-box ``radius < size/2`` are kept strict
    (by :data:`STRICT_MARGIN`) by clamping the fitted parameter; when both are fitted, the minor
    radius (the rounding radius) gives way.
    """
    nodes = body.node_keys()
    simple = {}
    for key, v in values.items():
        prefix, _, pname = key.rpartition(".")
        simple[key] = _clamp_simple(nodes[prefix], pname, v)
    out = {}
    for key, v in simple.items():
        prefix, _, pname = key.rpartition(".")
        out[key] = _clamp_cross(nodes[prefix], pname, v, _Getter(nodes[prefix], prefix, simple))
    return out


# ---------------------------------------------------------------------------------------------
# Loss
# ---------------------------------------------------------------------------------------------

def _view_loss(img, kind: str, target, weight, scale: float):
    """Image loss of one view (``scale``: 1 / the number of views); module-level, so a frozen step
    (:func:`sdfcsg.frozen.backward_frame`) sees the same function every iteration."""
    if kind in ("silhouette", "mask"):
        img = img[:, :, 3:4]
    elif img.shape[2] != 3:
        img = img[:, :, 0:3]
    diff = img - target
    err = dr.abs(diff) if kind == "l1" else dr.square(diff)
    if weight is not None:
        err = err * weight
    return dr.mean(err, axis=None) * scale


def _loss_args(kind: str, view: _View, scale: float) -> tuple:
    import mitsuba as mi

    if view.target_t is None:
        view.target_t = mi.TensorXf(view.target)
        if view.weight is not None:
            view.weight_t = mi.TensorXf(np.repeat(view.weight[..., None], view.target.shape[2], axis=2))
    return kind, view.target_t, view.weight_t, scale


def _value(v):
    x = to_numpy(v)
    return float(x) if np.ndim(x) == 0 else [float(c) for c in x]


# ---------------------------------------------------------------------------------------------
# fit
# ---------------------------------------------------------------------------------------------

def fit(body, targets, params, iterations: int = 200, lr: float = 0.02, loss: str = "l2", spp: int = 4,
        seed: int = 0, *, tol: float = 1e-5, patience: int = 10, lights=None, background=None,
        integrator: dict | None = None, vary_seed: bool = False, progress: bool = True,
        callback=None, lr_final: float | None = None, decorrelate: bool | None = None) -> FitResult:
    """Fit ``params`` of ``body`` (a node or :class:`Scene`) to target images; returns a :class:`FitResult`.

    ``targets``: list of ``(camera, image)`` or ``(camera, image, mask)``; images are numpy arrays
    (linear) or file paths (read with ``sdfcsg.load_image``, sRGB-decoded); ``camera=None`` or a
    bare image uses the scene's camera; ``mask``: per-pixel loss weights (H, W). Each view renders
    at its target's resolution. ``params``: dotted keys of ``body.params()``. ``loss``: ``"l1"``,
    ``"l2"`` (mean over pixels and channels) or ``"silhouette"`` / ``"mask"`` (L2 between the
    rendered coverage AOV and a mask target). ``lr``: Adam learning rate (world units per step,
    roughly); ``lr_final``: decay it exponentially to this value at the last iteration (default:
    constant). Stops early when the relative loss change stays below ``tol`` for ``patience``
    iterations. ``vary_seed``: new sample pattern each step (default: the same, so a target
    rendered with the same ``spp``/``seed`` is matched exactly at the true parameters).
    ``decorrelate`` (default: ``vary_seed``): differentiate an independent sample pattern, as
    ``mi.render`` does (see :func:`sdfcsg.frozen.backward_frame`). With one fixed pattern the loss
    is a deterministic function of the parameters, and one pass gives its own gradient (about
    one frame less per step); with a new pattern each step, independent samples keep the
    gradient that of the loss of the expected image.
    ``lights``, ``background``, ``integrator``: as :func:`sdfcsg.render`. ``callback(iteration,
    loss, values)`` is called after each step with the new (clamped) values by key.

    Raises KeyError for an unknown parameter key, ValueError for bad ``iterations``/``lr``/``loss``,
    :class:`FitError` when the loss or a gradient becomes non-finite.
    """
    from .frozen import backward_frame
    from .program.nodes import PARAMS_LOCK
    from .render import _check_seed, _check_spp, _load, mitsuba, param_key, render_loaded, scene_dict

    _check_args(iterations, lr, loss, tol, patience)
    if lr_final is not None and (isinstance(lr_final, bool) or not isinstance(lr_final, (int, float))
                                 or not math.isfinite(lr_final) or lr_final <= 0):
        raise ValueError(f"lr_final: expected a finite number > 0, got {lr_final!r}")
    spp, seed = _check_spp(spp), _check_seed(seed)
    if decorrelate is None:
        decorrelate = bool(vary_seed)
    if not isinstance(decorrelate, bool):
        raise ValueError(f"decorrelate: expected True, False or None, got {decorrelate!r}")
    if isinstance(body, Scene):
        src = body
    elif isinstance(body, Node):
        src = Scene(body=body)
    else:
        raise TypeError(f"body: expected an sdfcsg node or Scene, got {type(body).__name__}")
    keys = _resolve_keys(src.body, params)
    # The body cloned (Node.copy: shared nodes stay shared), the rest of the
    # scene as it is (native shapes may hold Mitsuba objects): the input is never touched.
    with PARAMS_LOCK:
        work = src.body.copy()
    scene = Scene(body=work, camera=src.camera, lights=copy.deepcopy(src.lights), background=src.background,
                  extra_shapes=dict(src.extra_shapes))
    mask_loss = loss in ("silhouette", "mask")
    views = _views(targets, scene, mask_loss)

    mi = mitsuba()
    aov = "mask" if mask_loss else None
    with PARAMS_LOCK:  # (new Mitsuba objects change the registry that other threads' recordings check)
        for v in views:
            v.scene = _load(scene_dict(scene, camera=v.camera, resolution=v.resolution, spp=spp, lights=lights,
                                       background=background, aov=aov, integrator=integrator))
            v.sp = mi.traverse(v.scene)
        before = [render_loaded(v.scene, spp=spp, seed=seed, aov=aov) for v in views]
    initial = {k: _value(work.params()[k]) for k in keys}

    opt = dr.opt.Adam(lr=float(lr))
    pkeys = {k: param_key(k) for k in keys}
    for k in keys:
        opt[k] = type(work.params()[k])(work.params()[k])

    def push():
        for v in views:
            for k in keys:
                v.sp[pkeys[k]] = opt[k]
            v.sp.update()

    history: list[float] = []
    converged, calm, it = False, 0, 0
    from tqdm import tqdm

    bar = tqdm(range(iterations), desc="fit", unit="it", disable=not progress or None, leave=False)
    try:
        for it in bar:
            if it == 0:  # what the bar waits for before its first tick (seconds, at dozens of parts)
                bar.set_postfix_str("first step: tracing and compiling (a new tree's kernels are cached after it)")
            s = seed + it if vary_seed else seed
            total = 0.0
            # A step at a time among renders and set_params of other threads (the callback outside).
            with PARAMS_LOCK:
                push()
                for i, v in enumerate(views):
                    # render + loss + dr.backward, recorded once and replayed (sdfcsg.frozen)
                    try:
                        value = backward_frame(v.scene, v.sp, _view_loss, _loss_args(loss, v, 1.0 / len(views)),
                                               spp=spp, seed=s, decorrelate=decorrelate)
                    except RuntimeError as e:
                        if "does not depend on the input variable" not in str(e):
                            raise
                        raise FitError(f"params: the {'mask' if mask_loss else 'image'} of view {i} does not "
                                       f"depend on {', '.join(map(repr, keys))} (e.g. an albedo with shading off "
                                       "or under a mask loss): nothing to fit") from None
                    total += float(value.array[0])
                _check_finite(it, total, {k: dr.grad(opt[k]) for k in keys}, initial)
                history.append(total)
                bar.set_postfix(loss=f"{total:.3e}")
                if total == 0.0:  # exactly matched (same sample pattern as the target): nothing to do
                    converged = True
                    break
                if lr_final is not None and iterations > 1:
                    opt.set_learning_rate(float(lr) * (float(lr_final) / float(lr)) ** (it / (iterations - 1)))
                opt.step()
                for k, val in clamp_params(work, {k: opt[k] for k in keys}).items():
                    opt[k] = type(opt[k])(dr.detach(val))
            if callback is not None:
                callback(it, total, {k: _value(opt[k]) for k in keys})
            if len(history) > 1:
                prev = history[-2]
                rel = abs(total - prev) / max(abs(prev), 1e-30)
                calm = calm + 1 if rel < tol else 0
                if calm >= patience:
                    converged = True
                    break
    finally:
        bar.close()
    # Leave plain (detached, opaque) values in the fitted body.
    with PARAMS_LOCK:
        final = {k: dr.detach(opt[k]) for k in keys}
        for v in views:
            for k in keys:
                v.sp[pkeys[k]] = type(final[k])(final[k])
            v.sp.update()
        work.set_params({k: _value(final[k]) for k in keys})
        after = [render_loaded(v.scene, spp=spp, seed=seed, aov=aov) for v in views]
    fitted = {k: _value(work.params()[k]) for k in keys}
    for v in views:  # free the Mitsuba scenes; the result keeps only numpy data
        v.scene = v.sp = v.target_t = v.weight_t = None
    return FitResult(params=fitted, initial=initial, history=history, body=work, converged=converged,
                     iterations=len(history), loss=loss, scene=scene, spp=spp, seed=seed, views=views,
                     before=before, after=after)


def _check_finite(it: int, loss: float, grads: dict, values: dict) -> None:
    """Raise :class:`FitError` naming the iteration and parameter on a NaN/inf loss or gradient."""
    for k, g in grads.items():
        g = np.asarray(g, dtype=np.float64)
        if not np.all(np.isfinite(g)):
            raise FitError(f"iteration {it}: non-finite gradient {g.ravel().tolist()} for parameter {k!r}")
    if not math.isfinite(loss):
        raise FitError(f"iteration {it}: non-finite loss {loss} (parameters {', '.join(repr(k) for k in grads)})")


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def _camera_arg(text: str, i: int) -> Camera:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--camera[{i}]: not valid JSON ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"--camera[{i}]: expected a JSON object like "
                         '{"origin": [4, 3, 2], "target": [0, 0, 0]}')
    fields = tuple(Camera.__dataclass_fields__)
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"--camera[{i}]: unknown keys {sorted(unknown)} (expected {', '.join(fields)})")
    try:
        return Camera(**d)
    except (TypeError, ValueError) as e:
        raise ValueError(f"--camera[{i}]: {e}") from None


def cli_fit(args) -> int:
    """``sdfcsg fit scene.json --target a.png [--target b.png] --param key ... -o fitted.json [--report dir]``."""
    scene = load_scene(args.scene, allow_paths=args.allow_paths)
    if args.camera:
        if len(args.camera) != len(args.target):
            raise ValueError(f"--camera: give one per --target ({len(args.target)} targets, "
                             f"{len(args.camera)} cameras)")
        cams = [_camera_arg(c, i) for i, c in enumerate(args.camera)]
    else:
        if len(args.target) > 1:
            raise ValueError("--camera: several --target images need one --camera each")
        if scene.camera is None:
            raise ValueError(f"--camera: {args.scene} has no camera; pass --camera JSON")
        cams = [scene.camera]
    result = fit(scene, [(c, t) for c, t in zip(cams, args.target)], params=args.param,
                 iterations=args.iterations, lr=args.lr, loss=args.loss, spp=args.spp, seed=args.seed)
    out = Scene(body=result.body, camera=scene.camera, lights=scene.lights, background=scene.background,
                extra_shapes=scene.extra_shapes)
    save_scene(out, args.output)
    for k, v in result.params.items():
        print(f"{k}: {result.initial[k]} -> {v}")
    print(f"loss {result.history[0]:.4g} -> {result.history[-1]:.4g} in {result.iterations} iterations; "
          f"wrote {args.output}")
    if args.report:
        result.save_report(args.report)
        print(f"report in {args.report}")
    return 0
