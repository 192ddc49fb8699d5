"""Fitting speed: iterations per second at 128x128 and 256x256, and the cost of a gradient step.

    python benchmarks/bench_fit.py [--res 128 256] [--iterations 20] [--spp 4] [--repeats 5]

For each resolution, on a box-minus-cylinder body seen by one camera, it measures side by side
(medians over ``--repeats`` runs, after a warm-up that compiles the kernels):

* a forward render (``mi.render`` without gradients),
* a forward + backward step (``mi.render`` with the fitted parameters attached, L2 loss,
  ``dr.backward``), and the ratio of the two,
* the same step recorded and replayed (``sdfcsg.frozen.backward_frame``, what ``sdfcsg.fit`` runs),
* a whole ``sdfcsg.fit`` run of ``--iterations`` steps (iterations per second).
"""

from __future__ import annotations

import argparse
import statistics
import time

import drjit as dr
import numpy as np

import sdfcsg as sc
from sdfcsg.frozen import backward_frame
from sdfcsg.render import mitsuba, param_key, scene_dict

KEYS = ("hole.radius", "hole.center")


def _body(r=0.4, c=(0.1, -0.1, 0.0)):
    return sc.box(1.6, name="cube") - sc.cylinder(r, 3.0, center=c, name="hole")


def _median(f, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench(res: int, iterations: int, spp: int, repeats: int) -> dict:
    mi = mitsuba()
    cam = sc.Camera(origin=(4.0, -3.0, 2.5), fov=40)
    target = sc.render(_body(), camera=cam, resolution=(res, res), spp=spp)
    body = _body(0.32, (-0.05, 0.05, 0.0))
    scene = mi.load_dict(scene_dict(body, camera=cam, resolution=(res, res), spp=spp))
    sp = mi.traverse(scene)
    T = mi.TensorXf(target)

    def forward():
        img = mi.render(scene, spp=spp, seed=0)
        dr.eval(img)
        dr.sync_thread()  # kernels run asynchronously: wait for them

    def l2(img, target):
        return dr.mean(dr.square(img - target), axis=None)

    def plain():
        dr.backward(l2(mi.render(scene, params=sp, spp=spp, seed=0, seed_grad=1), T))

    def frozen():
        backward_frame(scene, sp, l2, (T,), spp=spp, seed=0)

    def timed_step(how):
        """One forward+backward step with the fitted parameters attached, ``how``: plain or frozen."""
        def run():
            for k in KEYS:
                dr.enable_grad(sp[param_key(k)])
            sp.update()
            how()
            grads = [dr.grad(sp[param_key(k)]) for k in KEYS]
            dr.eval(grads)
            dr.sync_thread()
            for k in KEYS:
                dr.disable_grad(sp[param_key(k)])
            sp.update()
        return run

    step, frozen_step = timed_step(plain), timed_step(frozen)
    forward(), step(), frozen_step(), frozen_step(), frozen_step()  # compile, record
    t_fwd = _median(forward, repeats)
    t_step = _median(step, repeats)
    t_frozen = _median(frozen_step, repeats)

    def run_fit():
        sc.fit(body, [(cam, target)], list(KEYS), iterations=iterations, lr=0.01, spp=spp, tol=0.0, progress=False)

    run_fit()  # compile the fit's kernels
    t_fit = _median(run_fit, max(1, repeats // 2))
    return {"res": res, "forward_s": t_fwd, "step_s": t_step, "ratio": t_step / t_fwd,
            "frozen_step_s": t_frozen, "fit_it_per_s": iterations / t_fit}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    print(f"{'res':>5} {'forward ms':>11} {'fwd+bwd ms':>11} {'ratio':>6} {'frozen ms':>10} {'fit it/s':>9}")
    rows = []
    for r in a.res:
        row = bench(r, a.iterations, a.spp, a.repeats)
        rows.append(row)
        print(f"{r:>5} {1e3 * row['forward_s']:>11.1f} {1e3 * row['step_s']:>11.1f} {row['ratio']:>6.2f} "
              f"{1e3 * row['frozen_step_s']:>10.1f} {row['fit_it_per_s']:>9.2f}", flush=True)
    return rows


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
