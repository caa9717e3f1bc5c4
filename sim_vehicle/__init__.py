import bridge  # noqa: F401  (before numpy: one OpenBLAS thread, see bridge/__init__.py)
