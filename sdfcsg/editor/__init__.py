"""The editor: ``sdfcsg edit``, a browser page that edits a scene with live sphere-traced frames.

:mod:`.model` holds the document, the selection and the undo stack (every editor action is one
of its methods); :mod:`.viewer` renders frames on one worker thread that owns Dr.Jit;
:mod:`.server` is the Starlette app that connects the page to both.
"""
