"""Benchmarks; their figures go in docs/BENCHMARKS.md and docs/ACCURACY.md."""

from __future__ import annotations

from typing import Any

# the schemes the benchmarks compare: hairsim's integrators, and BDF2 (implicit, order 2)
SCHEMES = ("explicit", "implicit", "bdf2", "pbd")


def scheme_keys(name: str) -> dict[str, Any]:
    """The [simulation] keys of a scheme of SCHEMES."""
    if name == "bdf2":
        return {"integrator": "implicit", "order": 2}
    return {"integrator": name}
