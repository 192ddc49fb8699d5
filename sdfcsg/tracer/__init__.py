"""Sphere tracing of an SDF program in pure Dr.Jit: marching and the first-hit query (trace),
surface tests, normals, ambient occlusion, soft shadows (surface) and the visibility terms.
Nothing here imports Mitsuba."""
