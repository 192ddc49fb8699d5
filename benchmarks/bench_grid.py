"""Time and peak memory of evaluating an SDF grid chunked (z-slabs) versus in one kernel.

    python benchmarks/bench_grid.py [--n 256] [--chunk 4194304]

Each mode runs in a fresh subprocess so that ``ru_maxrss`` (peak resident set, which never
goes down) belongs to that mode alone. ``tracemalloc`` sees only Python/numpy allocations; Dr.Jit's
own buffers show up in ``ru_maxrss`` only. The body is the three-hole example.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import tracemalloc

MiB = 1024.0 * 1024.0


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def child(n: int, chunk: int) -> dict:
    import numpy as np

    import sdfcsg as sc
    from sdfcsg import mesh as M

    c = sc.cylinder(0.4, 3.0)
    body = (sc.sphere(1.0) & sc.box(1.6)) - c - c.rotate(90, (1, 0, 0)) - c.rotate(90, (0, 1, 0))
    grid = M.Grid(start=(-(n // 2),) * 3, shape=(n, n, n), spacing=2.2 / n)  # n^3 over [-1.1, 1.1]^3
    M.evaluate_grid(body, M.make_grid(body, 0.2), chunk_samples=chunk)  # compile the kernel first
    base = rss_mib()
    tracemalloc.start()
    t0 = time.perf_counter()
    vol = M.evaluate_grid(body, grid, chunk_samples=chunk, progress=False)
    dt = time.perf_counter() - t0
    _, py_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"shape": list(grid.shape), "samples": grid.size, "chunk": chunk, "seconds": dt,
            "rss_base_mib": base, "rss_peak_mib": rss_mib(), "tracemalloc_peak_mib": py_peak / MiB,
            "grid_mib": vol.nbytes / MiB, "checksum": float(np.float64(vol).sum())}


def run_mode(n: int, chunk: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", "--n", str(n), "--chunk", str(chunk)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=256, help="samples along each axis")
    p.add_argument("--chunk", type=int, default=None, help="samples per slab (default: sdfcsg's)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        from sdfcsg.mesh import DEFAULT_CHUNK_SAMPLES
        print(json.dumps(child(a.n, a.chunk or DEFAULT_CHUNK_SAMPLES)))
        return 0
    from sdfcsg.mesh import DEFAULT_CHUNK_SAMPLES
    chunk = a.chunk or DEFAULT_CHUNK_SAMPLES
    rows = {"chunked": run_mode(a.n, chunk), "unchunked": run_mode(a.n, a.n**3 * 2)}
    if rows["chunked"]["checksum"] != rows["unchunked"]["checksum"]:
        print("warning: chunked and unchunked grids differ", file=sys.stderr)
    print(f"grid {'x'.join(map(str, rows['chunked']['shape']))} = {rows['chunked']['samples']:,} samples, "
          f"float32 grid {rows['chunked']['grid_mib']:.1f} MiB")
    print(f"{'mode':<10} {'chunk':>12} {'seconds':>8} {'rss base':>9} {'rss peak':>9} {'rss +':>8} {'py peak':>8}")
    for mode, r in rows.items():
        print(f"{mode:<10} {r['chunk']:>12,} {r['seconds']:>8.2f} {r['rss_base_mib']:>8.0f}M "
              f"{r['rss_peak_mib']:>8.0f}M {r['rss_peak_mib'] - r['rss_base_mib']:>7.0f}M "
              f"{r['tracemalloc_peak_mib']:>7.0f}M")
    c = rows["chunked"]
    # The chunked path holds the numpy grid plus, per slab, Dr.Jit's output, its numpy copy and
    # two boolean masks (4 + 4 + 2 bytes a sample, rounded up to 12 for allocator slack).
    bound = c["grid_mib"] + 12 * chunk / MiB
    grew = c["rss_peak_mib"] - c["rss_base_mib"]
    print(f"chunked memory bound: grid {c['grid_mib']:.0f} MiB + 12 B x {chunk:,} samples/slab = "
          f"{bound:.0f} MiB; measured growth {grew:.0f} MiB -> {'within' if grew <= bound else 'ABOVE'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
