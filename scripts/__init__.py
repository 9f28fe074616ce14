"""Measurement, fuzz, fault and soak scripts: run from the repository root as `python -m scripts.NAME`.

Not installed (pyproject lists only fidex_graph and fidex.*); the tests import them from the
checkout. They use fidex as installed, the way a user's own script would.
"""
