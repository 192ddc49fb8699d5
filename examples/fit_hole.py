"""Recover the position and radius of a hole drilled through a box from two views.

    python examples/fit_hole.py [--out examples/output/fit_hole_report] [--res 64] [--iterations 150]

The targets are rendered from known parameters (radius 0.4, centre (0.15, -0.1, 0)); the fit
starts 25% off and reports the recovered values, a loss curve and before/target/after images.
The same fit from the command line, on ``examples/fit_hole.json`` and a target image:

    sdfcsg fit examples/fit_hole.json --target view.png --param hole.radius --param hole.center -o fitted.json
"""

from __future__ import annotations

import argparse
import os

import sdfcsg as sc

HERE = os.path.dirname(os.path.abspath(__file__))

TRUE = {"hole.radius": 0.4, "hole.center": [0.15, -0.1, 0.0]}
START = {"hole.radius": 0.3, "hole.center": [-0.05, 0.1, 0.0]}
CAMERAS = [sc.Camera(origin=(4.0, -3.0, 2.5), fov=40), sc.Camera(origin=(-3.0, -4.0, -2.0), fov=40)]


def body(values):
    """A 1.6 cube minus a vertical cylinder (the hole, along z)."""
    return sc.box(1.6, name="cube") - sc.cylinder(values["hole.radius"], 3.0, center=values["hole.center"],
                                                  name="hole")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "output", "fit_hole_report"),
                    help="report folder (default: examples/output/fit_hole_report, ignored by git)")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=150)
    a = ap.parse_args(argv)
    targets = [(cam, sc.render(body(TRUE), camera=cam, resolution=(a.res, a.res), spp=4)) for cam in CAMERAS]
    result = sc.fit(body(START), targets, params=list(TRUE), iterations=a.iterations, lr=0.02, loss="l2")
    for k, v in result.params.items():
        print(f"{k}: start {result.initial[k]}  fitted {v}  true {TRUE[k]}")
    print(f"loss {result.history[0]:.3g} -> {result.history[-1]:.3g} in {result.iterations} iterations")
    result.save_report(a.out)
    print(f"report in {a.out}/")
    return result


if __name__ == "__main__":
    main()
