"""Controllers defined outside hopopt for the sweep tests (imported by path, `sweep_helpers:...`)."""

from __future__ import annotations


def raising_controller(params):
    """A controller factory that fails: its runs must become `error` rows."""
    raise RuntimeError("this factory always fails")
