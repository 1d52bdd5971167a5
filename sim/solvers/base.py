"""What every solver shares: the per-step inputs and the scratch it owns.

A solver owns scratch only, rewritten every step: what a step carries over to the next
lives in the State it advances (sim.state), so a copy of the State is a checkpoint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.kernels.lanes import LANES, lane_groups, lane_major
from sim.model import Model
from sim.state import State

__all__ = ["Solver", "StepInputs"]


@dataclass(eq=False)
class StepInputs:
    """Inputs of one solver step, derived from Control by the Simulation."""

    gravity: np.ndarray  # [m/s^2] (3,) float64
    air_vel: np.ndarray  # [m/s] (V, 3) model dtype
    root_pos: np.ndarray  # [m] (S, 3) float64, roots at the end of the step
    root_frame: np.ndarray  # (S, 3, 3) float64, rows: direction, u1, u2


class Solver:
    """A solver is bound to one model (and owns its scratch); step() advances a State."""

    name = "base"
    # how far the last step was from converged, over a segment's rest length: pbd's
    # largest move of a vertex in its last Newton iteration, implicit's largest stretch
    # residual left by its projection (None: a solver that does not iterate)
    residual: float | None = None
    failures = 0  # strands whose system was not positive definite (a direct solver's)

    def __init__(self, model: Model) -> None:
        self.model = model
        self._no_flags = np.zeros(0, dtype=np.uint8)

    def _lanes(self, work_rows: int, state_rows: int, lanes: int = LANES) -> None:
        """Lane groups (sim.kernels.lanes), the model's per-vertex data in lane-major rows
        (mass, inv_mass, damping, drag, rest_length, stretch_k, bend_k with zeros where a
        vertex does not bend, bend_rest x 3) and per-partition lane scratch: work_rows and
        state_rows, both float64; groups of up to ``lanes`` strands.

        The lane state is float64 whatever the model's dtype, which sets only what is
        stored between calls (state, frames): float32 rounds a position more than a
        hair's own weight stretches a segment, so lengths computed in float32 would carry
        a tension of rounding noise larger than the real one, and the stiff spring's
        transverse term, tension / length, with it. Within a call the steps run on
        float64 copies; between calls a float32 state keeps a float64 copy of its
        positions (State.vertex_pos_exact, kernels.lanes.load_positions), taken back
        wherever it still rounds to the stored position, so that one step a call is
        float64's too. Errors: docs/ACCURACY.md, "Reading the chart" (float32); cost:
        docs/BENCHMARKS.md, "float64 lanes for every dtype"."""
        m = self.model
        so = m.strand_offsets
        self.groups, self.partition_groups = lane_groups(so, m.partition_strand_offsets, lanes)
        bend_k = m.vertex_bend_k.copy()
        bend_k[so[1:] - 1] = 0.0  # the tip has no bending
        if not m.clamped:
            bend_k[so[:-1]] = 0.0  # nor a spring root
        rows = np.column_stack([
            m.vertex_mass, m.vertex_inv_mass, m.vertex_damping, m.vertex_drag,
            m.segment_rest_length, m.segment_stretch_k, bend_k, m.vertex_bend_rest,
        ]).astype(m.dtype)  # fmt: skip
        self.lane_param = lane_major(rows, so, self.groups)
        P, width = m.partition_count, (m.max_strand_vertices + 1) * lanes
        self.lane_work = np.zeros((P, work_rows, width))
        self.lane_state = np.zeros((P, state_rows, width))
        self.lane_flags = np.zeros((P, lanes), dtype=np.uint8)
        self.partition_failures = np.zeros(P, dtype=np.int64)  # lanes whose solve failed

    def step(
        self,
        state: State,
        inputs: StepInputs,
        dt: float,
        *,
        length_tolerance: float = 0.0,
        bad: np.ndarray | None = None,
        steps: int = 1,
    ) -> int:
        """Advance ``state`` by ``steps`` steps of dt, each strand's steps in one pass while
        it is in cache, with the roots held at inputs.root_pos (a resting base; more than
        one step only with ``bad``). With ``bad`` ((S,) uint8) each strand also gets the
        post-step stages of a scene without a collider in the same pass: length projection
        within length_tolerance (0: none) with the velocity taking the move / dt, and the
        non-finite guard (bad[s] = 1 if any step flagged it). Returns the number of flagged
        strands (0 without ``bad``)."""
        raise NotImplementedError

    def _lane_args(
        self,
        state: State,
        inputs: StepInputs,
        dt: float,
        length_tolerance: float,
        bad: np.ndarray | None,
        steps: int,
    ) -> dict:
        """The arguments every lane step kernel takes (sim.kernels: step_explicit,
        step_pbd, step_implicit), for ``steps`` steps of ``state``."""
        if steps > 1 and bad is None:
            raise ValueError("more than one step per call needs the post-step stages (bad)")
        m = self.model
        return dict(
            strand_offsets=m.strand_offsets,
            groups=self.groups,
            partition_group_offsets=self.partition_groups,
            lane_param=self.lane_param,
            clamped=m.clamped,
            curved=m.has_rest_curvature,
            gravity=inputs.gravity,
            air_vel=inputs.air_vel,
            root_pos=inputs.root_pos,
            root_frame=inputs.root_frame,
            h=float(dt),
            steps=int(steps),
            length_tolerance=float(length_tolerance),
            finish=bad is not None,
            work=self.lane_work,
            lane_state=self.lane_state,
            flags=self.lane_flags,
            failures=self.partition_failures,
            pos=state.vertex_pos,
            vel=state.vertex_vel,
            exact_pos=state.vertex_pos_exact,
            bad=self._no_flags if bad is None else bad,
        )
