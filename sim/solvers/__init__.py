"""Integrators behind one interface: Solver(model).step(state, inputs, dt)."""

from __future__ import annotations

from sim.model import Model
from sim.solvers.base import Solver, StepInputs
from sim.solvers.explicit import SolverExplicit
from sim.solvers.implicit import SolverImplicit
from sim.solvers.pbd import SolverPbd

__all__ = [
    "SOLVERS",
    "Solver",
    "SolverExplicit",
    "SolverImplicit",
    "SolverPbd",
    "StepInputs",
    "make_solver",
]

SOLVERS: dict[str, type[Solver]] = {
    "explicit": SolverExplicit,
    "implicit": SolverImplicit,
    "pbd": SolverPbd,
}


def make_solver(name: str, model: Model, *, iterations: int = 4, order: int = 1) -> Solver:
    """The solver ``name`` for model; ``order`` (2: BDF2) applies to implicit only."""
    if name not in SOLVERS:
        raise ValueError(f"unknown integrator {name!r}; expected one of {', '.join(SOLVERS)}")
    if name == "explicit":
        return SolverExplicit(model)
    if name == "implicit":
        return SolverImplicit(model, iterations=iterations, order=order)
    return SOLVERS[name](model, iterations=iterations)
