"""Runtime: the plant (numpy), controller laws, the 200 Hz / 50 Hz loop and the `deploy` command.

Depends on numpy, scipy and osqp only; it never imports jax, python-control, cvxpy or casadi.
"""
