"""The editor: ``sdfcsg edit``, a browser page that edits a scene with live sphere-traced frames.

:mod:`.model` holds the document, the selection and the undo stack (every editor action is one
of its methods); :mod:`.viewer` renders frames on one worker thread that owns Dr.Jit;
:mod:`.server` is the Starlette app that connects the page to both.

Each of the three is made of parts, one module a concern:

- model: :mod:`.document` (op limits, :class:`~.document.EditError`, shared helpers),
  :mod:`.history` (undo stack), :mod:`.values` (parameter and light edits), :mod:`.tree`
  (structural edits), :mod:`.files` (Save, Save as, autosave, recovery);
- viewer: :mod:`.scenes` (applying documents, loading scenes), :mod:`.frames` (rendering,
  refinement, delivery), :mod:`.jobs` (pick, export, screenshot, compare, fit), :mod:`.pick`
  (ray picking), :mod:`.checks` (argument checks);
- server: :mod:`.app` (clients, frames, the websocket loop), :mod:`.protocol` (messages and
  their jobs), :mod:`.security` (token, Host, Origin), :mod:`.http_handlers` (page, downloads,
  uploads), :mod:`.messages` (field checks, JSON out).

The model's and the viewer's parts never import the server's, and the model and the viewer do
not import each other.
"""
