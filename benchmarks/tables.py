"""The benchmark tables of README.md and benchmarks/README.md, generated from benchmarks/results.json.

    python benchmarks/tables.py            # rewrite the tables in both files
    python benchmarks/tables.py --check    # exit 1 if a committed table differs from the results

Each table sits between ``<!-- tables:NAME begin -->`` and ``<!-- tables:NAME end -->`` in its
file; only the lines between the markers are rewritten. Measurements are not copied into prose:
a new run (``bench_perf.py --write-results``, ``bench_editor.py --write-results``,
``bench_mesh.py --write-results``) followed by this script updates every figure the documents
quote. Standard library only (no sdfcsg import): it runs in seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results.json")
#: The files whose tables this script writes, and the tables each holds.
FILES = {os.path.join(ROOT, "README.md"): ("readme",),
         os.path.join(HERE, "README.md"): ("perf", "targets", "editor", "mesh", "render_loop", "structural", "large",
                                                  "warmup")}
#: Frames of the holes/extra comparison against the mesh (``bench_perf.MASK_FRAMES``).
MASK_FRAMES = 4


def _ms(s: float) -> str:
    """Seconds as milliseconds with three significant digits (as seconds from 1 s on)."""
    return f"{s:.3g} s" if s >= 1.0 else f"{1e3 * s:.3g} ms"


def _x(v: float, digits: int = 3) -> str:
    return f"{v:.{digits}g}"


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _machine(res: dict) -> str:
    return res.get("machine", "machine not recorded")


def _cpu(m: dict) -> str:
    return f"{m['model']}, {m['cpus']} cores{', AVX-512' if m.get('avx512f') else ''}"


def readme(res: dict) -> list[str]:
    """The README's summary: evaluation speed, frame ratios against the mesh path, the edit loop."""
    ns = list(res["eval"])
    out = [f"Medians of one run of `bench_perf.py` on {_machine(res)}, "
           f"{res['config']['res']}x{res['config']['res']}, 1 spp:", ""]
    out += _table([""] + [f"N={n}" for n in ns], [
        ["SDF evaluation, G primitive-evals/s (pruned, exact)"] +
        [f"{res['eval'][n]['pruned_gprim_s']:.1f}" for n in ns],
        ["... vs numpy on the same tree"] + [f"{res['eval'][n]['best_vs_numpy']:.0f}x" for n in ns],
        ["depth frame, sdfcsg / Mitsuba mesh"] + [f"{res['render'][n]['depth_ratio']:.2f}" for n in ns],
        ["full frame (Lambert+AO+shadows) / Mitsuba `direct`"] +
        [f"{res['render'][n]['full_ratio']:.2f}" for n in ns],
    ])
    e, d = res["edit"], res["diff"]
    out += [""] + _table([f"N={e['n']}", "sdfcsg", "mesh path", "ratio"], [
        ["edit -> full image (`sc.EditView`)", _ms(e["view_full_s"]), _ms(e["mesh_full_s"]),
         f"{e['view_full_ratio']:.3f}"],
        ["edit -> depth image (`sc.EditView`)", _ms(e["view_depth_s"]), _ms(e["mesh_depth_s"]),
         f"{e['view_depth_ratio']:.3f}"],
        ["differentiable step (as `sc.fit`) / frozen frame", _ms(d["frozen_step_s"]), "-", f"{d['ratio']:.2f}"],
    ])
    return out


def perf(res: dict) -> list[str]:
    """Every section of ``bench_perf.py``'s results."""
    cfg = res["config"]
    out = [f"`bench_perf.py`, {_machine(res)}; medians, paths compared in the same run.", ""]
    if "eval" in res:
        pts = next(iter(res["eval"].values()))["points"]
        pts = f"2^{pts.bit_length() - 1}" if pts & (pts - 1) == 0 else str(pts)
        out += [f"**SDF evaluation**, G primitive-evaluations/s ({pts} points in the bounds box; pruned: exact, "
                "points Z-ordered; unsorted: the same points in random order; cutoff: exact only where f < D, "
                "as tracing uses it):", ""]
        out += _table(["N", "numpy", "plain", "pruned", "unsorted", "cutoff", "best vs numpy", "pruned == plain"],
                      [[n, f"{r['numpy_gprim_s']:.2f}", f"{r['plain_gprim_s']:.2f}", f"{r['pruned_gprim_s']:.2f}",
                        f"{r['pruned_unsorted_gprim_s']:.2f}", f"{r['pruned_cutoff_gprim_s']:.2f}",
                        f"{r['best_vs_numpy']:.0f}x", str(r["pruned_equal"])] for n, r in res["eval"].items()])
    if "render" in res:
        out += ["", f"**Frames**, {cfg['res']}x{cfg['res']}, 1 spp: sdfcsg (`render_frame`) against Mitsuba on "
                "the `to_manifold(48)` mesh (depth: `aov` integrator; full: `direct`); first frame: the first full "
                "frame in the process (tracing and compile, or a hit in the disk kernel cache):", ""]
        out += _table(["N", "triangles", "sdf depth", "mesh depth", "ratio", "sdf full", "mesh direct", "ratio",
                       "first frame"],
                      [[n, str(r["triangles"]), _ms(r["sdf_depth_s"]), _ms(r["mesh_depth_s"]),
                        f"{r['depth_ratio']:.2f}", _ms(r["sdf_full_s"]), _ms(r["mesh_full_s"]),
                        f"{r['full_ratio']:.2f}", _ms(r["sdf_full_first_s"])] for n, r in res["render"].items()])
    if res.get("render_compare"):
        out += ["", f"**Depth masks** (pixels): pruned against unpruned tracing, and against the mesh in "
                f"{MASK_FRAMES} jittered frames each (holes: background in every sdfcsg frame and a surface in "
                "every mesh frame; extra: the other way round):", ""]
        out += _table(["N", "pruned vs plain: mask pixels", "max depth difference", "holes", "extra"],
                      [[n, str(c["mask_diff_pixels"]), f"{c['depth_max_diff']:.2g}", str(c["mesh_holes"]),
                        str(c["mesh_extra"])] for n, c in res["render_compare"].items()])
    if "edit" in res:
        e = res["edit"]
        out += ["", f"**Edit loop**, N={e['n']}, {e['res']}x{e['res']}: `set_params` of one centre -> finished image "
                "in numpy; `render_frame` re-traces every pixel, `EditView` only those the edit can change; mesh "
                "path: `to_manifold` booleans, a new Mitsuba scene, render:", ""]
        out += _table(["image", "render_frame", "EditView", "mesh path", "ratios", "EditView traced"],
                      [[k, _ms(e[f"sdf_{k}_s"]), _ms(e[f"view_{k}_s"]), _ms(e[f"mesh_{k}_s"]),
                        f"{e[f'{k}_ratio']:.3f} / {e[f'view_{k}_ratio']:.3f}",
                        f"{100 * e[f'view_{k}_fraction']:.1f}% of the pixels"] for k in ("full", "depth")])
        out += ["", f"Of which `set_params` and the box refit (Python): {_ms(e['sdf_prepare_s'])} per edit."]
    if "growth" in res:
        g = res["growth"]
        out += ["", f"**Growth** with N ({cfg['res']}x{cfg['res']}): depth frames with the integrator's `cast` on "
                "and off (the pruned union march), side by side; steps per pinhole ray entering the box (cast: "
                "leaf-march steps; union: union evaluations):", ""]
        out += _table(["N", "depth", "full", "depth, cast on", "cast off", "off / on", "steps, cast", "steps, union"],
                      [[n, _ms(r["depth_s"]), _ms(r["full_s"]), _ms(r["depth_cast_s"]), _ms(r["depth_union_s"]),
                        f"{r['cast_ratio']:.2f}", f"{r['cast_steps_per_box_ray']:.1f}",
                        f"{r['union_steps_per_box_ray']:.1f}"] for n, r in g["per_n"].items()])
        out += ["", f"Against resolution (N={g['n_res']}):", ""]
        out += _table(["resolution", "depth", "full"],
                      [[f"{rr}x{rr}", _ms(r["depth_s"]), _ms(r["full_s"])] for rr, r in g["per_res"].items()])
    if "first" in res:
        f = res["first"]
        out += ["", f"**First image**, N={f['n']}, {f['res']}x{f['res']} full image, in a fresh process: from process "
                "start, after the imports, after `mi.set_variant`; cold: empty Dr.Jit kernel cache, warm: a second "
                "process on that cache:", ""]
        out += _table(["path", "cold", "after imports", "after variant", "warm", "after imports", "after variant"],
                      [[p] + [_ms(f[f"{p}_{w}{part}_s"]) for w in ("cold", "warm")
                              for part in ("", "_after_import", "_after_floor")] for p in ("sdf", "mesh")])
        out += ["", f"Python and `import sdfcsg, mitsuba` alone: {_ms(f['import_only_s'])}."]
    if "diff" in res:
        d = res["diff"]
        out += ["", f"**Differentiable step**, N={d['n']}, {d['res']}x{d['res']}, an image loss's forward + backward "
                "w.r.t. one centre, in blocks alternating with the frozen forward frame "
                f"({_ms(d['forward_frozen_s'])}; unfrozen {_ms(d['forward_s'])}):", ""]
        out += _table(["step", "time", "/ frozen frame", "kernels per step"], [
            ["frozen, one pass (`backward_frame(decorrelate=False)`, as `sc.fit`)", _ms(d["frozen_step_s"]),
             f"{d['ratio']:.2f}", str(d["kernels_per_step"])],
            ["frozen, decorrelated (`backward_frame()`, as `mi.render`)", _ms(d["decorrelated_step_s"]),
             f"{d['ratio_decorrelated']:.2f}", str(d["kernels_per_decorrelated_step"])],
            [f"frozen, one pass, gradients on all {d['n']} centres", _ms(d["all_centres_step_s"]),
             f"{d['ratio_all_centres']:.2f}", "-"],
            ["`mi.render` + `dr.backward`", _ms(d["step_s"]), f"{d['ratio_plain']:.2f}",
             str(d["kernels_per_plain_step"])],
        ])
        out += ["", f"Frozen and plain steps give the same gradients: {d['grads_agree']}."]
    return out


def targets(res: dict) -> list[str]:
    """The targets ``bench_perf.py`` checks, with the measured value."""
    rows = []
    for t in res.get("targets", []):
        v = t["value"]
        rows.append([t["target"], _x(v) if isinstance(v, float) else str(v),
                     "met" if t["ok"] else f"**missed** by {t['missed_by']}"])
    return [f"`bench_perf.py`, {_machine(res)}:", ""] + _table(["target", "measured", ""], rows)


def editor(res: dict) -> list[str]:
    """``bench_editor.py``'s measures against their targets (units from the key names)."""
    e = res["editor"]

    def unit(k):
        return "fps" if "fps" in k else ("s" if k.endswith("_s") else "ms")

    rows = [[f"`{k}`", f"{e[k]:.3g} {unit(k)}", f"{goal:.3g} {unit(k)}"]
            for k, goal in e["targets"].items() if e.get(k) is not None]
    if e.get("add_later_median_ms") is not None:
        rows.append(["`add_later_median_ms` (kernels seen before)", f"{e['add_later_median_ms']:.3g} ms", "-"])
    head = [f"`bench_editor.py`, {e['resolution']}, {e['machine']}:", ""]
    return head + _table(["measure", "measured", "target"], rows)


def mesh(res: dict, depth: int = 7) -> list[str]:
    """``bench_mesh.py``: marching cubes against dual contouring at one octree depth."""
    m = res["mesh"]
    mc = m["machine"]
    cpu = f"{mc['cpus']} cores, {mc['arch']}{', AVX-512' if mc.get('avx512f') else ''}, Python {mc['python']}"

    def pair(r, key, fmt):
        vals = [r[k].get(key) for k in ("marching_cubes", "dual_contouring")]
        return " / ".join("-" if v is None else format(v, fmt) for v in vals)

    rows = []
    for r in m["rows"]:
        if r["depth"] != depth:
            continue
        parts = pair(r, "components", "d") + (f" ({r['exact_components']})" if r.get("exact_components") else "")
        rows.append([r["body"].replace("_", " "), pair(r, "edge_surface_mean_cells", ".2g") + "; " +
                     pair(r, "edge_surface_max_cells", ".2g"), pair(r, "faces", "d"), parts,
                     pair(r, "volume_rel_err", ".1e"), pair(r, "time_s", ".2g") + " s"])
    return ([f"`bench_mesh.py`, octree depth {depth}, isomesh {m.get('isomesh')}, {cpu}; medians; each cell: marching "
             "cubes / dual contouring:", ""] +
            _table(["body", "edge distance, cells: mean; max", "faces", "parts (exact)", "volume error", "time"], rows))


def render_loop(res: dict) -> list[str]:
    """``bench_render_loop.py``: ``sc.render`` in a loop against ``render_frame`` of a loaded scene."""
    r = res["render_loop"]
    cpu = f"{_cpu(r['machine'])}, code: {r['code']}"
    names = {"render_frame": "`render_frame`, one loaded scene", "render_loaded": "the same, with the numpy image",
             "same": "`sc.render`, new bodies, equal values (kept scene)",
             "recolor": "`sc.render`, new bodies, new values (kept scene)",
             "moved": "`sc.render`, new bodies, new bounds (loads anew)", "off": "`sc.render`, cache off",
             "edited": "`render_frame` after `set_params` (new values)"}
    rows = [[names.get(k, k), _ms(r["median_s"][k]), _x(v) + "x"] for k, v in r["ratio_to_render_frame"].items()]
    return ([f"`bench_render_loop.py`, N={r['n']}, {r['res']}x{r['res']} depth, 1 spp, medians of {r['repeats']}, "
             f"{cpu}; ratios to `render_frame` timed in the same turns; cached images equal to fresh ones: "
             f"{r['bit_identical']}:", ""] + _table(["path", "median", "ratio"], rows))


def _host_and_avx2(res: dict, key: str, script: str, table) -> list[str]:
    """``table(run, code)`` of the runs ``res[key]`` (the host's code) and ``res[key + "_avx2"]``
    (``--avx2``), where present, one after the other."""
    out = []
    for k, code in ((key, "host code"), (f"{key}_avx2", "AVX2 code (`--avx2`)")):
        if res.get(k) is not None:
            out += table(res[k], code) + [""]
    return out[:-1] if out else [f"(no `{script}` results)"]


def structural(res: dict) -> list[str]:
    """``bench_structural.py``: a structural edit to its finished frame, tape against inlined."""
    def table(r, code):
        rows = []
        for row in r["rows"]:
            if "timeout_s" in row:
                rows.append([str(row["n"]), row["evaluator"], f"> {_ms(row['timeout_s'])} (timed out)", "-", "-", "-"])
                continue
            e = row["edit"]
            rows.append([str(row["n"]), row["evaluator"], _ms(e["wall_s"]), _ms(e["llvm_s"]), f"{e['compiled']:.0f}",
                         _ms(row["second_s"])])
        return ([f"`bench_structural.py`, {r['size']}x{r['size']}, 1 spp, EditView frames, {code}, "
                 f"{_cpu(r['machine'])}; medians of {r['repeats']}, empty kernel cache:", ""] +
                _table(["N", "evaluator", "edit to finished frame", "LLVM", "kernels compiled", "next frame"], rows))
    return _host_and_avx2(res, "structural", "bench_structural.py", table)


def large(res: dict) -> list[str]:
    """``bench_large.py``: depth frames of large bodies against the exact mesh's, first frames, memory."""
    def table(r, code):
        mesh = {row["n"]: row for row in r["rows"] if "mesh_s" in row}
        rows = []
        for row in r["rows"]:
            name = f"{row['n']:,}"
            if "skipped" in row:
                continue
            if row.get("timed_out") or "error" in row:
                rows.append([name, row["config"], f"> {_ms(row['timeout_s'])}" if row.get("timed_out") else "failed",
                             "-", "-", "-", "-"])
                continue
            ref = mesh.get(row["n"])
            ratio = _x(row["frame_s"] / ref["mesh_s"]) + "x" if ref else "-"
            rows.append([name, row["config"], _ms(row["first_from_construction_s"]), _ms(row["frame_s"]),
                         _ms(ref["mesh_s"]) if ref else "-", ratio, f"{row['sdf_peak_rss_mb']:.0f} MB"])
        return ([f"`bench_large.py`, {r['res']}x{r['res']} depth, 1 spp, medians of {r['repeats']}, {code}, "
                 f"{_cpu(r['machine'])}; empty kernel cache; integrator settings: "
                 + ", ".join(f"{k} `{json.dumps(v)}`" for k, v in r["configs"].items()) + ":", ""] +
                _table(["N", "evaluator", "first frame from construction", "frame", "mesh frame (Mitsuba)",
                        "frame / mesh", "peak memory (before the mesh)"], rows))
    return _host_and_avx2(res, "large", "bench_large.py", table)


def warmup(res: dict) -> list[str]:
    """``bench_warmup.py``: the editor's longest frames after a structural edit, with and without the helper."""
    def ms(v):
        return "-" if v is None else _ms(v / 1e3)

    def table(r, code):
        rows = []
        for row in r["rows"]:
            if "timeout_s" in row:
                rows.append([str(row["n"]), row["mode"], f"> {_ms(row['timeout_s'])} (timed out)"] + ["-"] * 5)
                continue
            rows.append([str(row["n"]), row["mode"], ms(row["first_ms"]), ms(row["longest_ms"]), ms(row["gap_ms"]),
                         _ms(row["final_s"]), ms(row["refine_ms"]),
                         "-" if row["warm_s"] is None else _ms(row["warm_s"])])
        return ([f"`bench_warmup.py`, {r['size'][0]}x{r['size'][1]}, refined to {r['max_spp']} spp, {code}, "
                 f"{_cpu(r['machine'])}; medians of {r['repeats']} structural edits, each followed by a "
                 f"{r['drag_s']:g} s drag; empty kernel cache:", ""] +
                _table(["N", "mode", "edit's first frame", "longest frame", "longest gap in the drag",
                        "edit to refined image", "refinement pass after", "helper's time"], rows))
    return _host_and_avx2(res, "warmup", "bench_warmup.py", table)


GENERATORS = {"readme": readme, "perf": perf, "targets": targets, "editor": editor, "mesh": mesh,
              "render_loop": render_loop, "structural": structural, "large": large, "warmup": warmup}


def generate(res: dict) -> dict[str, str]:
    """Every table's markdown, by name."""
    return {name: "\n".join(fn(res)) for name, fn in GENERATORS.items()}


def fill(text: str, tables: dict[str, str], names) -> str:
    """``text`` with the lines between each named table's markers replaced by that table."""
    for name in names:
        pat = re.compile(rf"(<!-- tables:{name} begin -->\n).*?(<!-- tables:{name} end -->)", re.S)
        if not pat.search(text):
            raise ValueError(f"no <!-- tables:{name} begin/end --> markers")
        table = tables[name]
        text = pat.sub(lambda m, table=table: m.group(1) + "\n" + table + "\n\n" + m.group(2), text, count=1)
    return text


def load(path: str = RESULTS) -> dict:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def stale(results: str = RESULTS) -> list[str]:
    """The files whose committed tables differ from what ``results`` gives."""
    tables = generate(load(results))
    out = []
    for path, names in FILES.items():
        with open(path, encoding="utf-8") as f:
            text = f.read()
        if fill(text, tables, names) != text:
            out.append(path)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 if a table is out of date")
    ap.add_argument("--results", default=RESULTS, help="results file (default: the tracked benchmarks/results.json)")
    a = ap.parse_args(argv)
    if a.check:
        bad = stale(a.results)
        for path in bad:
            print(f"{os.path.relpath(path, ROOT)}: tables differ from {os.path.relpath(a.results, ROOT)}; run "
                  "python benchmarks/tables.py", file=sys.stderr)
        return 1 if bad else 0
    tables = generate(load(a.results))
    for path, names in FILES.items():
        with open(path, encoding="utf-8") as f:
            text = f.read()
        new = fill(text, tables, names)
        if new != text:
            with open(path, "w", encoding="utf-8") as f:
                f.write(new)
            print(f"wrote {os.path.relpath(path, ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
