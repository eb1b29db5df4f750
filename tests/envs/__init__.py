"""Envs of the tests' own, each registered under its own gymnasium id, for ``env.id`` to name.

Importable as ``tests.envs`` from the checkout (pytest's ``pythonpath``, and the working
directory of the runs the tests launch), so the processes a launch spawns import them too.
"""
