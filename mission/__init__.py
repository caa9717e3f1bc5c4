import contracts  # noqa: F401  (before numpy: one OpenBLAS thread, see contracts/__init__.py)
