"""Fitting primitive parameters to target images by differentiable sphere tracing.

>>> result = fit(body, targets=[(cam1, img1), (cam2, "view2.png")], params=["ball.radius", "hole.center"],
...              iterations=200, lr=0.02, loss="l2")
>>> result.params["ball.radius"], result.history[-1]
>>> result.save_report("fit/")

The settings are the fields of :class:`FitConfig`: ``fit(..., config=FitConfig(...))``, and a
keyword argument of ``fit`` overrides one field.

Each target view is a Mitsuba scene loaded once; all views share one copy of the body, whose
chosen parameters are Adam (``dr.opt.Adam``) variables written into the scenes with
``SceneParameters.update`` every step, so the kernels are compiled once and reused. Gradients
come from ``mi.render`` (the ``sdfcsg`` integrator: implicit-step hit points plus the soft
silhouette term of :mod:`sdfcsg.tracer.visibility`).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import drjit as dr
import numpy as np

from .camera import Camera
from .frozen import backward_frame
from .images import load_image, save_image, srgb_decode
from .limits import check_seed, check_spp
from .program.constraints import MIN_POSITIVE, STRICT_MARGIN, clamp_params  # noqa: F401 (part of this API)
from .program.nodes import PARAMS_LOCK, Node, to_numpy
from .render import load_dict, mitsuba, param_key, render_loaded, scene_dict
from .scene import Scene

#: Loss names; "mask" is an alias of "silhouette".
LOSSES = ("l1", "l2", "silhouette", "mask")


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
# Settings and argument checks
# ---------------------------------------------------------------------------------------------

def _is_int(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, np.integer))


def _is_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


@dataclass
class FitConfig:
    """Settings of :func:`fit`; bad values raise ValueError naming the field.

    ``iterations``: most Adam steps. ``lr``: Adam learning rate (world units per step, roughly);
    ``lr_final``: decay it exponentially to this value at the last iteration (None: constant).
    ``loss``: ``"l1"``, ``"l2"`` (mean over pixels and channels) or ``"silhouette"`` / ``"mask"``
    (L2 between the rendered coverage AOV and a mask target). ``spp``, ``seed``: samples and
    sample pattern of every view. Stops early when the relative loss change stays below ``tol``
    for ``patience`` iterations.
    ``vary_seed``: new sample pattern each step (default: the same, so a target rendered with the
    same ``spp``/``seed`` is matched exactly at the true parameters). ``decorrelate`` (None:
    ``vary_seed``): differentiate an independent sample pattern, as ``mi.render`` does (see
    :func:`sdfcsg.frozen.backward_frame`). With one fixed pattern the loss is a deterministic
    function of the parameters and one pass gives its own gradient; with a new pattern each
    step, independent samples keep the gradient that of the loss of the expected image.
    ``lights``, ``background``, ``integrator``: as :func:`sdfcsg.render`. ``progress``: show a
    progress bar. ``callback(iteration, loss, values)`` is called after each step with the new
    (clamped) values by key.
    """

    iterations: int = 200
    lr: float = 0.02
    loss: str = "l2"
    spp: int = 4
    seed: int = 0
    tol: float = 1e-5
    patience: int = 10
    lr_final: float | None = None
    vary_seed: bool = False
    decorrelate: bool | None = None
    lights: list[dict] | None = None
    background: Any = None
    integrator: dict | None = None
    progress: bool = True
    callback: Callable | None = None

    def __post_init__(self):
        if not _is_int(self.iterations) or self.iterations < 1:
            raise ValueError(f"iterations: expected a positive integer, got {self.iterations!r}")
        if not _is_number(self.lr) or not math.isfinite(self.lr) or self.lr <= 0:
            raise ValueError(f"lr: expected a finite number > 0, got {self.lr!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss: unknown loss {self.loss!r} (expected one of {', '.join(LOSSES)})")
        if not _is_number(self.tol) or not self.tol >= 0:
            raise ValueError(f"tol: expected a number >= 0, got {self.tol!r}")
        if not _is_int(self.patience) or self.patience < 1:
            raise ValueError(f"patience: expected a positive integer, got {self.patience!r}")
        if self.lr_final is not None and (not _is_number(self.lr_final) or not math.isfinite(self.lr_final)
                                          or self.lr_final <= 0):
            raise ValueError(f"lr_final: expected a finite number > 0, got {self.lr_final!r}")
        self.spp, self.seed = check_spp(self.spp), check_seed(self.seed)
        if self.decorrelate is not None and not isinstance(self.decorrelate, bool):
            raise ValueError(f"decorrelate: expected True, False or None, got {self.decorrelate!r}")
        if self.callback is not None and not callable(self.callback):
            raise ValueError(f"callback: expected a function (iteration, loss, values), got {self.callback!r}")

    @property
    def mask_loss(self) -> bool:
        return self.loss in ("silhouette", "mask")


_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(FitConfig))


def _config(config, options: dict) -> FitConfig:
    """``config`` (default: :class:`FitConfig`'s defaults) with ``options`` overriding its fields, checked."""
    if config is not None and not isinstance(config, FitConfig):
        raise TypeError(f"config: expected a FitConfig, got {type(config).__name__}")
    unknown = [k for k in options if k not in _CONFIG_FIELDS]
    if unknown:
        raise TypeError(f"fit() got unexpected keyword argument(s) {', '.join(map(repr, unknown))} "
                        f"(the settings are the FitConfig fields: {', '.join(_CONFIG_FIELDS)})")
    return dataclasses.replace(config if config is not None else FitConfig(), **options)


def _as_target_image(img, i, mask_loss: bool) -> np.ndarray:
    """A target as linear float32 (H, W, C). 8/16-bit integer arrays are what image files hold:
    decoded as sRGB as :func:`sdfcsg.load_image` does (a mask: scaled to [0, 1], not decoded)."""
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

# The rules and the clamp live with the node types (sdfcsg.program.constraints); the fit clamps
# after every step with clamp_params, imported above.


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


def plain_value(v):
    """A parameter value as plain Python: a float, or a list of floats for a vector."""
    x = to_numpy(v)
    return float(x) if np.ndim(x) == 0 else [float(c) for c in x]


# ---------------------------------------------------------------------------------------------
# fit
# ---------------------------------------------------------------------------------------------

def fit(body, targets, params, *, config: FitConfig | None = None, **options) -> FitResult:
    """Fit ``params`` of ``body`` (a node or :class:`Scene`) to target images; returns a :class:`FitResult`.

    ``targets``: list of ``(camera, image)`` or ``(camera, image, mask)``; images are numpy arrays
    (linear) or file paths (read with ``sdfcsg.load_image``, sRGB-decoded); ``camera=None`` or a
    bare image uses the scene's camera; ``mask``: per-pixel loss weights (H, W). Each view renders
    at its target's resolution. ``params``: dotted keys of ``body.params()``.
    ``config``: a :class:`FitConfig` (default: its defaults); keyword arguments override its
    fields (``iterations=200, lr=0.02, loss="l2", spp=4, ...``).

    Raises KeyError for an unknown parameter key, ValueError for a bad setting (naming it),
    TypeError for an unknown keyword, :class:`FitError` when the loss or a gradient becomes
    non-finite.
    """
    cfg = _config(config, options)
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
    mask_loss = cfg.mask_loss
    views = _views(targets, scene, mask_loss)
    spp, seed, loss, iterations, lr, lr_final = cfg.spp, cfg.seed, cfg.loss, cfg.iterations, cfg.lr, cfg.lr_final
    decorrelate = cfg.vary_seed if cfg.decorrelate is None else cfg.decorrelate

    mi = mitsuba()
    aov = "mask" if mask_loss else None
    with PARAMS_LOCK:  # (new Mitsuba objects change the registry that other threads' recordings check)
        for v in views:
            v.scene = load_dict(scene_dict(scene, camera=v.camera, resolution=v.resolution, spp=spp,
                                           lights=cfg.lights, background=cfg.background, aov=aov,
                                           integrator=cfg.integrator))
            v.sp = mi.traverse(v.scene)
        before = [render_loaded(v.scene, spp=spp, seed=seed, aov=aov) for v in views]
    initial = {k: plain_value(work.params()[k]) for k in keys}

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

    bar = tqdm(range(iterations), desc="fit", unit="it", disable=not cfg.progress or None, leave=False)
    try:
        for it in bar:
            if it == 0:  # the first step traces and compiles: say so while the bar waits
                bar.set_postfix_str("first step: tracing and compiling (a new tree's kernels are cached after it)")
            s = seed + it if cfg.vary_seed else seed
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
            if cfg.callback is not None:
                cfg.callback(it, total, {k: plain_value(opt[k]) for k in keys})
            if len(history) > 1:
                prev = history[-2]
                rel = abs(total - prev) / max(abs(prev), 1e-30)
                calm = calm + 1 if rel < cfg.tol else 0
                if calm >= cfg.patience:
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
        work.set_params({k: plain_value(final[k]) for k in keys})
        after = [render_loaded(v.scene, spp=spp, seed=seed, aov=aov) for v in views]
    fitted = {k: plain_value(work.params()[k]) for k in keys}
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
