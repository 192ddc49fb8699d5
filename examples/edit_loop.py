"""An edit loop: one part of a body moves, and ``sc.EditView`` re-traces only what it can change.

Run ``python examples/edit_loop.py [--res 512] [--frames 24] [--out DIR]``; prints, per frame,
the time from the edit to the finished image and the share of the pixels that were traced, and
(with ``--out``) writes the frames as PNGs.
"""

import argparse
import os
import time

import numpy as np

import sdfcsg as sc
from sdfcsg.render import mitsuba, scene_dict


def build():
    """A table with a hole, a post and a ball whose shadow falls on the table."""
    table = sc.box((2.4, 2.4, 0.2), center=(0.0, 0.0, -0.6), name="table") - sc.cylinder(
        0.3, 1.0, center=(-0.6, 0.5, -0.6), name="hole")
    post = sc.box((0.3, 0.3, 0.8), center=(0.7, -0.6, -0.1), name="post", albedo=(0.3, 0.5, 0.8))
    ball = sc.sphere(0.25, center=(0.0, 0.0, 0.5), name="ball", albedo=(0.85, 0.4, 0.2))
    return table | post | ball


def main(res: int = 512, frames: int = 24, out: str | None = None) -> list[tuple[float, float]]:
    """Render ``frames`` frames of the ball circling over the table; (seconds, traced share) each."""
    mi = mitsuba()
    body = build()
    camera = sc.Camera(origin=(3.2, -2.6, 2.4), target=(0.0, 0.0, -0.2), fov=45)
    scene = mi.load_dict(scene_dict(body, camera=camera, resolution=(res, res), spp=1))
    view = sc.EditView(scene)
    stats = []
    for i in range(frames):
        a = 2 * np.pi * i / max(frames, 1)
        t0 = time.perf_counter()
        body.set_params({"ball.center": [0.6 * np.cos(a), 0.6 * np.sin(a), 0.5]})
        img = np.array(view.render())  # the finished image, in numpy
        stats.append((time.perf_counter() - t0, view.fraction))
        kind = "incremental" if view.incremental else "full"
        print(f"frame {i:3d}: {1e3 * stats[-1][0]:7.1f} ms  {kind:11s} traced {100 * view.fraction:5.1f}% "
              "of the pixels")
        if out:
            os.makedirs(out, exist_ok=True)
            sc.save_image(os.path.join(out, f"frame{i:03d}.png"), img)
    return stats


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--res", type=int, default=512, help="image width and height (a multiple of 4)")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--out", default=None, help="folder for the frames as PNGs")
    a = p.parse_args()
    main(a.res, a.frames, a.out)
