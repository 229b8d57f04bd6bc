"""The plant of the seed paper, written once and array-namespace generic (numpy or jax.numpy)."""
