"""Synthesis: jax simulation, designs, tuning, selection and the `synthesize` command."""

import jax

jax.config.update("jax_enable_x64", True)
