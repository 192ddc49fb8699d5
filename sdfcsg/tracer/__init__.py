"""Sphere tracing of an SDF program in pure Dr.Jit: marching, surface refinement, normals,
ambient occlusion, soft shadows and the visibility terms. Nothing here imports Mitsuba."""
