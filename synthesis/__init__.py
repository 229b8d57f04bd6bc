"""Synthesis: jax simulation, designs, tuning, selection and the `synthesize` command.

Importing it has no global effect: see :mod:`synthesis.jaxsetup` for float64.
"""
