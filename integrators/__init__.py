"""Mitsuba integrator plugins of sdfcsg (installed as ``sdfcsg.integrators``)."""
