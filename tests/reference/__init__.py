"""Slow NumPy twins of the kernels and analytic reference solutions."""
