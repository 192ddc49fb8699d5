"""Quickstart: a sphere/box intersection with three cylindrical holes, rendered with sdfcsg.

Run ``python examples/quickstart.py``; writes ``examples/output/quickstart.png`` (ignored by
git), or with ``--update-gallery`` the tracked ``examples/images/quickstart.png``.
"""

import argparse
import os
import time

import sdfcsg as sc

HERE = os.path.dirname(os.path.abspath(__file__))
ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--update-gallery", action="store_true", help="write examples/images/quickstart.png")
args = ap.parse_args()
folder = os.path.join(HERE, "images" if args.update_gallery else "output")

# Each primitive carries its own albedo; a cut surface shows the albedo of the cutter.
c = sc.cylinder(0.4, 3.0, albedo=(0.85, 0.35, 0.2), name="hole")
body = ((sc.sphere(1.0, name="ball", albedo=(0.8, 0.8, 0.78)) & sc.box(1.6, albedo=(0.25, 0.45, 0.8), name="cube"))
        - c - c.rotate(90, (1, 0, 0)) - c.rotate(90, (0, 1, 0)))

camera = sc.Camera(origin=(4, 3, 2), target=(0, 0, 0), up=(0, 0, 1), fov=40)
t0 = time.perf_counter()
img = sc.render(body, camera=camera, resolution=(512, 384), spp=16, seed=0)
print(f"rendered 512x384 at 16 spp in {time.perf_counter() - t0:.2f} s")
sc.save_image(os.path.join(folder, "quickstart.png"), img)  # save_image creates the folder

# Parameters are live: change the radius of the ball and render again.
body.set_params({"ball.radius": 0.9})
depth = sc.render(body, camera=camera, resolution=(256, 192), aov="depth")
print(f"depth range {depth[depth > 0].min():.3f} .. {depth.max():.3f}")
