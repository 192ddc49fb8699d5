"""The SDF program: node types (primitives, booleans, transforms, modifiers), their parameters,
bounds and constraints, and the evaluators built from a tree (atoms, the pruned evaluator, the
cast). Pure Dr.Jit and numpy; nothing here imports Mitsuba or a layer above.

Evaluators walk a tree by the nodes' roles and public protocol (:mod:`.walk`); the tracer consumes
a body through the :class:`.program.SDFProgram` interface (:mod:`.program`, :mod:`.accel`)."""
