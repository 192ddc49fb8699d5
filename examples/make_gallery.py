"""Build the example scene files and render them: into ``examples/output/`` (ignored by git).

Run ``python examples/make_gallery.py [--spp 32] [--out DIR]``; ``--update-gallery`` writes the
tracked ``examples/*.json`` and ``examples/images/*.png`` instead. Each scene can also be
rendered with the CLI: ``sdfcsg render examples/holes.json -o holes.png --res 512x384 --spp 16``.
"""

import argparse
import os
import time

import sdfcsg as sc
from sdfcsg.scene import Scene, load_scene, save_scene

HERE = os.path.dirname(os.path.abspath(__file__))
SKY = {"type": "constant", "radiance": [0.18, 0.2, 0.24]}


def holes():
    """The classic: (sphere & box) minus three orthogonal cylinders, with the default lights."""
    c = sc.cylinder(0.4, 3.0, albedo=(0.85, 0.35, 0.2), name="hole")
    body = ((sc.sphere(1.0, name="ball", albedo=(0.8, 0.8, 0.78)) & sc.box(1.6, albedo=(0.25, 0.45, 0.8), name="cube"))
            - c - c.rotate(90, (1, 0, 0)) - c.rotate(90, (0, 1, 0)))
    return Scene(body=body, camera=sc.Camera(origin=(4, 3, 2), target=(0, 0, 0), fov=40))


def smooth_blend():
    """Smooth booleans: blobs blended by a smooth union, a torus carved out with a smooth difference."""
    blobs = sc.union(sc.sphere(0.7, center=(-0.6, 0, 0), albedo=(0.9, 0.55, 0.2)),
                     sc.sphere(0.55, center=(0.6, 0.1, 0.2), albedo=(0.3, 0.6, 0.9)),
                     sc.capsule((0, -0.2, -0.6), (0.2, 0.3, 0.8), 0.25, albedo=(0.5, 0.85, 0.4)),
                     k=0.35, name="blend")
    ring = sc.torus(0.72, 0.12, center=(-0.6, 0.0, 0.05), albedo=(0.95, 0.95, 0.9))  # a belt groove
    body = sc.difference(blobs, ring, k=0.12)
    lights = [SKY, {"type": "directional", "direction": [-0.5, -0.4, -0.75], "irradiance": [2.4, 2.3, 2.1]}]
    return Scene(body=body, camera=sc.Camera(origin=(3.2, -3.0, 1.8), target=(0, 0, 0.05), fov=42),
                 lights=lights)


def floor_shadow():
    """A body resting on a native Mitsuba rectangle: soft SDF shadows and contact AO on the floor."""
    arch = sc.rounded_box((1.8, 0.6, 1.2), 0.08, center=(0, 0, 0.6), albedo=(0.75, 0.3, 0.25)) \
        - sc.cylinder(0.45, 1.0, center=(0, 0, 0), albedo=(0.95, 0.8, 0.3)).rotate(90, (1, 0, 0))
    ball = sc.sphere(0.35, center=(0.9, -0.9, 0.35), albedo=(0.3, 0.5, 0.85), name="ball")
    body = arch | ball | sc.torus(0.35, 0.1, center=(-0.9, -0.8, 0.1), albedo=(0.4, 0.75, 0.4))
    floor = {"type": "rectangle", "to_world": {"scale": 6.0},
             "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.7, 0.68]}}}
    lights = [SKY, {"type": "directional", "direction": [-0.55, 0.35, -0.75], "irradiance": [2.6, 2.5, 2.3]}]
    return Scene(body=body, camera=sc.Camera(origin=(3.5, -4.0, 2.6), target=(0, 0, 0.4), fov=40),
                 lights=lights, extra_shapes={"floor": floor})


def csg_ground():
    """Everything in the SDF: a CSG half-space ground joined with pillars (AO in the creases)."""
    ground = sc.plane((0, 0, 1), 0.0, albedo=(0.6, 0.6, 0.62))
    pillars = [sc.cylinder(0.18, 1.6, center=(x, y, 0.8), albedo=(0.85, 0.8, 0.7))
               for x, y in ((-0.8, -0.8), (0.8, -0.8), (-0.8, 0.8), (0.8, 0.8))]
    roof = sc.box((2.2, 2.2, 0.2), center=(0, 0, 1.7), albedo=(0.7, 0.3, 0.25)) - sc.sphere(0.6, center=(0, 0, 1.7))
    body = sc.union(ground, *pillars, roof, sc.sphere(0.4, center=(0, 0, 0.4), albedo=(0.3, 0.5, 0.9)), k=0.05)
    lights = [SKY, {"type": "point", "position": [2.5, -1.5, 3.0], "intensity": [14.0, 13.0, 12.0]}]
    return Scene(body=body, camera=sc.Camera(origin=(3.4, -3.0, 3.6), target=(0, 0, 0.6), fov=45),
                 lights=lights)


SCENES = {"holes": holes, "smooth_blend": smooth_blend, "floor_shadow": floor_shadow, "csg_ground": csg_ground}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--res", default="512x384")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--out", default=os.path.join(HERE, "output"),
                       help="folder for the scene files and images (default: examples/output)")
    where.add_argument("--update-gallery", action="store_true",
                       help="write the tracked examples/*.json and examples/images/*.png")
    args = ap.parse_args(argv)
    res = tuple(int(v) for v in args.res.split("x"))
    scenes, images = (HERE, os.path.join(HERE, "images")) if args.update_gallery else (args.out, args.out)
    os.makedirs(scenes, exist_ok=True)
    written = []
    for name, build in SCENES.items():
        path = os.path.join(scenes, f"{name}.json")
        save_scene(build(), path)
        scene = load_scene(path)  # render what the file says
        t0 = time.perf_counter()
        img = sc.render(scene, resolution=res, spp=args.spp, seed=0)
        sc.save_image(os.path.join(images, f"{name}.png"), img)
        written += [path, os.path.join(images, f"{name}.png")]
        print(f"{name:14s} {res[0]}x{res[1]} {args.spp} spp: {time.perf_counter() - t0:.2f} s")
    return written


if __name__ == "__main__":
    main()
