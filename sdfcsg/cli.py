"""Command line interface: ``sdfcsg info | render | fit | mesh | compare | edit``.

Every subcommand is here: its arguments and the few lines that call the library function of its
module (``render``, ``fit``, ``mesh.export``, ``compare``, ``editor.server.serve``). The modules
are imported when their subcommand runs, so ``sdfcsg --help`` starts quickly.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--res: expected WIDTHxHEIGHT, e.g. 512x384, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"--res: width and height must be positive, got {text!r}")
    return w, h


def _version(dist: str, module) -> str:
    """A package's version: its ``__version__`` or else its installed distribution's metadata."""
    from importlib import metadata

    v = getattr(module, "__version__", None)
    if v:
        return str(v)
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def cmd_info(args) -> int:
    import drjit as dr
    import manifold3d
    import mitsuba as mi
    import numpy as np

    import sdfcsg
    from sdfcsg import backend

    mi.set_variant(backend.variant())
    print(f"sdfcsg     {sdfcsg.__version__}")
    print(f"drjit      {dr.__version__}")
    print(f"mitsuba    {mi.__version__}  (variant {mi.variant()})")
    print(f"backend    {backend.BACKEND}  ({backend.ENV}: {' | '.join(backend.VARIANTS)})")
    print(f"manifold3d {_version('manifold3d', manifold3d)}")
    print(f"numpy      {np.__version__}")
    print(f"libLLVM    {sdfcsg.LLVM_PATH}")
    print(f"node types {', '.join(sorted(sdfcsg.REGISTRY))}")
    return 0


#: Samples per pass of ``sdfcsg render`` (the progress bar advances per pass).
RENDER_PASS_SPP = 4


def cmd_render(args) -> int:
    """``sdfcsg render scene.json -o out.png --res WxH --spp N [--aov name] [--seed S]``."""
    from tqdm import tqdm

    from .images import LINEAR_FORMATS, aov_for_display, save_image
    from .limits import check_frame, check_resolution, check_seed, check_spp
    from .program.nodes import PARAMS_LOCK
    from .render import DEFAULT_RESOLUTION, check_aov, load_dict, render_loaded, scene_dict
    from .scene import load_scene

    resolution = check_resolution(args.res or DEFAULT_RESOLUTION, "--res")
    spp = check_spp(args.spp if args.spp is not None else 16, "--spp")
    seed = check_seed(args.seed)
    aov = check_aov(args.aov)
    scene_obj = load_scene(args.scene, allow_paths=args.allow_paths)
    n_full, rest = divmod(spp, RENDER_PASS_SPP)
    passes = [RENDER_PASS_SPP] * n_full + ([rest] if rest else [])
    check_frame(resolution, passes[0], "--spp")
    with tqdm(total=spp, unit="spp", desc=f"render {os.path.basename(args.scene)}", disable=None) as bar:
        with PARAMS_LOCK:
            scene = load_dict(scene_dict(scene_obj, resolution=resolution, spp=passes[0], aov=aov))
        acc = None
        for i, n in enumerate(passes):
            # Distinct seeds per pass; the same --seed reproduces the same image.
            img = render_loaded(scene, spp=n, seed=(seed * 7919 + i) % 2**32, aov=aov) * (n / spp)
            acc = img if acc is None else acc + img
            bar.update(n)
    ext = os.path.splitext(args.output)[1].lower()
    if ext in LINEAR_FORMATS:
        save_image(args.output, acc)
    else:
        shown, srgb = aov_for_display(acc, aov)
        save_image(args.output, shown, srgb=srgb)
    print(f"wrote {args.output} ({resolution[0]}x{resolution[1]}, {spp} spp{', aov ' + aov if aov else ''})")
    return 0


def _camera_arg(text: str, i: int):
    """``--camera`` JSON as an :class:`sdfcsg.Camera`; errors name the flag and its index."""
    from .camera import Camera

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


def cmd_fit(args) -> int:
    """``sdfcsg fit scene.json --target a.png [--target b.png] --param key ... -o fitted.json [--report dir]``."""
    from .fit import FitConfig, fit
    from .scene import Scene, load_scene, save_scene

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
    config = FitConfig(iterations=args.iterations, lr=args.lr, loss=args.loss, spp=args.spp, seed=args.seed)
    result = fit(scene, list(zip(cams, args.target)), params=args.param, config=config)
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


def cmd_mesh(args) -> int:
    """``sdfcsg mesh scene.json -o body.stl --edge 0.01 [--method exact]``."""
    from .mesh import export
    from .scene import load_scene

    scene = load_scene(args.scene, allow_paths=args.allow_paths)
    method = getattr(args, "method", None) or "marching_cubes"
    mesh = export(getattr(scene, "body", scene), args.output, edge_length=args.edge, method=method)
    print(f"{args.output}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
          f"volume {mesh.volume:.6g}, area {mesh.area:.6g}, watertight {mesh.is_watertight}")
    return 0


def cmd_compare(args) -> int:
    """``sdfcsg compare scene.json [--points N] [--sheet sheet.png] [--seed S]``: print the table."""
    from .compare import compare
    from .scene import load_scene

    scene = load_scene(args.scene, allow_paths=args.allow_paths)
    report = compare(getattr(scene, "body", scene), points=args.points, seed=args.seed, sheet=args.sheet)
    print(report.table())
    return 0


def cmd_edit(args) -> int:
    """``sdfcsg edit [scene.json] [--host H] [--port P] [--no-browser] [--res WxH] [--no-warmup]``: serve the editor."""
    from .editor.server import serve

    return serve(args.scene, host=args.host, port=args.port, open_browser=not args.no_browser,
                 allow_paths=tuple(args.allow_paths), resolution=args.res or (512, 384), warmup=not args.no_warmup)


def _scene_argument(parser) -> None:
    parser.add_argument("scene", help="scene file (sdfcsg-scene JSON)")
    parser.add_argument("--allow-path", action="append", default=[], dest="allow_paths", metavar="FOLDER",
                        help="a folder outside the scene file's own that its file names may point into "
                             "(repeatable)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sdfcsg", description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)

    sub.add_parser("info", help="print versions, variant, backend and the libLLVM in use").set_defaults(func=cmd_info)

    r = sub.add_parser("render", help="render a scene file to an image")
    _scene_argument(r)
    r.add_argument("-o", "--output", default="out.png")
    r.add_argument("--res", type=_resolution, default=None, help="WIDTHxHEIGHT")
    r.add_argument("--spp", type=int, default=None)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--aov", default=None, help="depth | normal | mask | albedo | ao")
    r.set_defaults(func=cmd_render)

    f = sub.add_parser("fit", help="fit scene parameters to target images")
    _scene_argument(f)
    f.add_argument("--target", action="append", required=True,
                   help="target image; repeat for several views (camera from --camera or the scene)")
    f.add_argument("--camera", action="append", default=None, help="JSON camera per target")
    f.add_argument("--param", action="append", required=True, help="dotted parameter key")
    f.add_argument("--iterations", type=int, default=200)
    f.add_argument("--lr", type=float, default=0.02)
    f.add_argument("--loss", default="l2")
    f.add_argument("--spp", type=int, default=4)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--report", default=None, help="folder for the fit report")
    f.add_argument("-o", "--output", required=True, help="fitted scene file")
    f.set_defaults(func=cmd_fit)

    m = sub.add_parser("mesh", help="export the SDF body as a mesh")
    _scene_argument(m)
    m.add_argument("-o", "--output", required=True)
    m.add_argument("--edge", type=float, default=0.02)
    m.add_argument("--method", choices=("marching_cubes", "exact"), default="marching_cubes",
                   help="exact: the mesh-boolean solid, sharp edges (hard booleans only)")
    m.set_defaults(func=cmd_mesh)

    c = sub.add_parser("compare", help="SDF versus exact mesh-boolean agreement report")
    _scene_argument(c)
    c.add_argument("--points", type=int, default=100_000)
    c.add_argument("--sheet", default=None, help="write an image sheet (SDF | mesh | difference)")
    c.add_argument("--seed", type=int, default=0)
    c.set_defaults(func=cmd_compare)

    e = sub.add_parser("edit", help="edit a scene in the browser with live frames (a local server)")
    e.add_argument("scene", nargs="?", default=None,
                   help="scene file to edit (a new file name starts a new scene; none: a new scene, Save as names it)")
    e.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    e.add_argument("--port", type=int, default=0, help="port (default 0: a free one)")
    e.add_argument("--no-browser", action="store_true", help="only print the URL, do not open a browser")
    e.add_argument("--allow-path", action="append", default=[], dest="allow_paths", metavar="FOLDER",
                   help="a folder outside the scene file's own that its file names may point into (repeatable)")
    e.add_argument("--res", type=_resolution, default=None, help="viewport WIDTHxHEIGHT (default 512x384)")
    e.add_argument("--no-warmup", action="store_true",
                   help="compile a new structure's inlined kernels in this process (a pause), not in a helper process")
    e.set_defaults(func=cmd_edit)
    return p


def main(argv=None) -> int:
    """Run the command line; every error ends in one line on stderr and a non-zero status
    (2: bad input, 1: anything else, 130: interrupted); ``--debug`` shows the traceback."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"sdfcsg {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001  (one line per error; the traceback only with --debug)
        if args.debug:
            raise
        # KeyError's str() is the repr of its argument; show the message itself.
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        if isinstance(e, OSError) and e.filename is not None and str(e.filename) not in msg:
            msg = f"{e.filename}: {e.strerror or msg}"
        bad_input = isinstance(e, (ValueError, TypeError, KeyError, OSError))
        ours = type(e).__module__.startswith("sdfcsg")  # FitError, SceneError, ...: their message says it all
        kind = "" if bad_input or ours else f"{type(e).__name__}: "
        print(f"sdfcsg {args.command}: error: {kind}{msg or type(e).__name__} (--debug for the traceback)",
              file=sys.stderr)
        return 2 if bad_input else 1


if __name__ == "__main__":
    sys.exit(main())
