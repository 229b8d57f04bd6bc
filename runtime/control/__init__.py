"""Controller laws as (init, update) pairs on explicit state, array-namespace generic."""
