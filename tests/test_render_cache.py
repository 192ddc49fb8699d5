"""sc.render's loaded scenes kept by structure and settings (sdfcsg.render_cache): kept scenes give
the fresh image bit for bit, never a stale one, keep no user body, and serve threads."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.render import render
from sdfcsg.scene import Scene

CACHE_CAM = sc.Camera(origin=(4.5, 3.2, 2.6), target=(0.0, 0.0, 0.2), fov=40)
CACHE_RES = (40, 32)


def _cache_body(cut=0.35, albedo=(0.8, 0.4, 0.2), k=0.2, axis=(0.0, 0.0, 1.0), name="ball", spread=1.2,
                more=False, roll=0):
    """Ten union items (a pruning hierarchy below the root), a smooth union, a rotation and a
    hole along x whose radius ``cut`` leaves the body's bounds as they are; ``roll``: the ring
    of boxes in another order (the same solid and bounds, another pruning hierarchy)."""
    ball = sc.sphere(0.7, name=name, albedo=albedo) - sc.cylinder(cut, 2.0).rotate(90.0, (0.0, 1.0, 0.0))
    blob = sc.union(sc.sphere(0.3, center=(0.0, 0.0, 0.9)), sc.sphere(0.25, center=(0.2, 0.0, 1.1)), k=k)
    ring = [sc.box((0.3, 0.3, 0.3), center=(spread * np.cos(a), spread * np.sin(a), 0.0))
            for a in np.linspace(0.0, 2 * np.pi, 8, endpoint=False)]
    ring = ring[roll:] + ring[:roll]
    extra = [sc.sphere(0.2, center=(0.0, 0.0, -1.0))] if more else []
    return sc.union(ball, blob.rotate(20.0, axis=axis), *ring, *extra)


@pytest.fixture
def cache():
    render.cache_clear()
    yield render.cache
    render.cache_clear()


def _fresh(body, **kw):
    """``render`` with the cache off: a scene loaded for this call alone."""
    size, render.cache.size = render.cache.size, 0
    try:
        return render(body, **kw)
    finally:
        render.cache.size = size


@pytest.mark.parametrize("aov", [None, "depth", "normal", "mask", "albedo", "ao"])
def test_kept_scenes_give_the_fresh_image_bit_for_bit(aov, cache):
    kw = dict(camera=CACHE_CAM, resolution=CACHE_RES, spp=2, aov=aov)
    first = _cache_body()
    base = render(first, **kw)
    assert np.array_equal(base, _fresh(_cache_body(), **kw))
    changed = []
    for body in (_cache_body(), _cache_body(cut=0.25), _cache_body(albedo=(0.2, 0.7, 0.3)),
                 _cache_body(cut=0.3, albedo=(0.5, 0.5, 0.5)), _cache_body()):
        hits = cache.info()["hits"]
        img = render(body, **kw)
        assert cache.info()["hits"] == hits + 1  # the scene kept for the first body
        assert np.array_equal(img, _fresh(body, **kw))
        changed.append(not np.array_equal(img, base))
    assert changed[0] is False and changed[-1] is False
    if aov in (None, "depth", "albedo"):  # (the new values show)
        assert any(changed)
    # The first body is as it was (the kept scene took the others' values into a copy).
    assert np.array_equal(_fresh(first, **kw), base)
    assert all(np.array_equal(np.asarray(v), np.asarray(w)) for v, w in
               zip(first.params().values(), _cache_body().params().values()))
    # The same node edited in place between calls.
    body = _cache_body()
    render(body, **kw)
    body.set_params({"ball.radius": 0.72})
    assert np.array_equal(render(body, **kw), _fresh(body, **kw))


@pytest.mark.parametrize("integrator", [{"prune": False}, {"cast": False}, {"shading": False, "max_steps": 64}])
def test_kept_scenes_of_other_integrator_settings(integrator, cache):
    kw = dict(camera=CACHE_CAM, resolution=CACHE_RES, spp=1, aov="depth", integrator=integrator)
    base = render(_cache_body(), **kw)
    images = []
    for body in (_cache_body(cut=0.25), _cache_body(), _cache_body(roll=2), _cache_body(spread=1.25)):
        images.append(render(body, **kw))
        assert np.array_equal(images[-1], _fresh(body, **kw))
    assert np.array_equal(images[1], base) and not np.array_equal(images[0], base)
    assert cache.info()["hits"] >= 2


def test_kept_scenes_never_give_a_stale_image(cache):
    kw = dict(camera=CACHE_CAM, resolution=CACHE_RES, spp=1)
    base = render(_cache_body(), **kw)
    light = [{"type": "directional", "direction": [0.3, -0.5, -0.8], "irradiance": {"type": "rgb", "value": [3, 3, 3]}}]
    cases = {
        "structure": (_cache_body(more=True), {}),
        "smoothness": (_cache_body(k=0.0), {}),
        "smoothing radius (bounds)": (_cache_body(k=0.35), {}),
        "rotation axis": (_cache_body(axis=(1.0, 0.0, 0.0)), {}),
        "bounds": (_cache_body(spread=1.3), {}),
        "hierarchy": (_cache_body(roll=3), {}),
        "name": (_cache_body(name="orb"), {}),
        "camera": (_cache_body(), {"camera": sc.Camera(origin=(4.0, -3.0, 2.0), target=(0.0, 0.0, 0.2))}),
        "lights": (_cache_body(), {"lights": light}),
        "background": (_cache_body(), {"lights": [], "background": (0.1, 0.2, 0.3)}),
        "resolution": (_cache_body(), {"resolution": (36, 32)}),
        "spp": (_cache_body(), {"spp": 3}),
        "seed": (_cache_body(), {"seed": 7}),
        "aov": (_cache_body(), {"aov": "normal"}),
        "integrator": (_cache_body(), {"integrator": {"max_steps": 6}}),
    }
    for what, (body, extra) in cases.items():
        args = {**kw, **extra}
        img = render(body, **args)
        assert np.array_equal(img, _fresh(body, **args)), what
        if what not in ("name", "hierarchy"):  # (the same image: other keys, another pruning order)
            assert img.shape != base.shape or not np.array_equal(img, base), what
        # Back to the first body and settings: its image again.
        assert np.array_equal(render(_cache_body(), **kw), base), what
    # A node renamed in place between calls: other parameter keys, another scene.
    body = _cache_body()
    render(body, **kw)
    body.children[0].name = "hole"
    misses = cache.info()["misses"]
    assert np.array_equal(render(body, **kw), _fresh(body, **kw))
    assert cache.info()["misses"] == misses + 1


def test_kept_scenes_of_scene_objects_with_native_shapes(cache):
    floor = {"type": "rectangle", "to_world": {"translate": [0.0, 0.0, -0.8], "scale": 3.0},
             "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}}
    lights = [{"type": "directional", "direction": [0.2, 0.3, -1.0], "irradiance": 2.0}]

    def scene(**kw):
        return Scene(body=_cache_body(**kw), camera=CACHE_CAM, lights=lights, extra_shapes={"floor": floor})

    base = render(scene(), resolution=CACHE_RES, spp=1)
    for kw in ({}, {"cut": 0.25}, {"albedo": (0.3, 0.3, 0.9)}):
        hits = cache.info()["hits"]
        img = render(scene(**kw), resolution=CACHE_RES, spp=1)
        assert cache.info()["hits"] == hits + 1
        assert np.array_equal(img, _fresh(scene(**kw), resolution=CACHE_RES, spp=1))
        assert np.array_equal(img, base) == (kw == {})


def test_the_cache_is_bounded_and_keeps_no_user_body(cache):
    import gc
    import weakref

    kw = dict(camera=CACHE_CAM, resolution=(16, 16), spp=1, aov="depth")
    refs = []
    for i in range(cache.size + 2):
        body = sc.union(*[sc.sphere(0.3, center=(0.4 * j, 0.0, 0.0)) for j in range(i + 2)])
        render(body, **kw)
        refs.append(weakref.ref(body))
        assert len(cache) == min(i + 1, cache.size)
    del body
    gc.collect()
    assert all(r() is None for r in refs)
    render.cache_clear()
    assert len(cache) == 0 and cache.info()["hits"] == 0


def test_the_cache_skips_what_it_cannot_compare(cache, monkeypatch):
    kw = dict(camera=CACHE_CAM, resolution=(16, 16), spp=1, aov="depth")
    spot = [{"type": "spot", "to_world": mi.ScalarTransform4f().look_at([3, 2, 4], [0, 0, 0], [0, 0, 1]),
             "intensity": 20.0}]
    render(_cache_body(), lights=spot, **kw)  # a Mitsuba object
    render(_cache_body(), shapes={"other": sc.csg_shape(sc.sphere(0.2, center=(0, 0, 2)))}, **kw)  # another body
    body = _cache_body()
    r = dr.detach(body.params()["ball.radius"])
    dr.enable_grad(r)
    body.set_params({"ball.radius": r})  # a parameter with gradients
    render(body, **kw)
    assert len(cache) == 0
    monkeypatch.setattr(cache, "size", 0)  # the cache off
    render(_cache_body(), **kw)
    assert len(cache) == 0


def test_kept_scenes_serve_threads(cache):
    import threading

    kw = dict(camera=CACHE_CAM, resolution=CACHE_RES, spp=1, aov="depth")
    cuts = (0.2, 0.25, 0.3, 0.35)
    want = {c: _fresh(_cache_body(cut=c), **kw) for c in cuts}
    out, errors = [], []

    def work(i):
        try:
            for j in range(6):
                c = cuts[(i + j) % len(cuts)]
                out.append((c, render(_cache_body(cut=c), **kw)))
        except Exception as e:  # (reported below)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(out) == 18
    assert all(np.array_equal(img, want[c]) for c, img in out)
    assert cache.info()["hits"] >= 17
