"""The contact that knows the segment: the length step after a push
(`constraints.contact_length`), after two pushes by a crease's two faces
(`constraints.contact_corner`), and the BSP push back through the face a segment came in
by (`bsp._push_bsp` with a parent).

Stated tolerances: positions 1e-12 m (closed forms in float64); the nearest point of
the plane at the length bound against 20,000 points of that circle: within 1e-6 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.kernels.bsp import _bsp_scratch, _push_bsp, build_bsp_tree, default_directions
from sim.kernels.constraints import contact_corner, contact_length, follow_leader

REST, TOL = 0.004, 0.01
Q = (0.0, 0.0, -1.0)  # the parent's own segment (only used for a zero-length child)


def _plane_circle_nearest(j, y, n, bound, samples=20_000):
    """Brute force: the point of the circle {n.(x - y) = 0, |x - j| = bound} nearest y."""
    below = float(n @ (y - j))
    foot = j + below * n
    r = math.sqrt(bound * bound - below * below)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    t = np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False)
    ring = foot + r * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
    return ring[np.argmin(np.linalg.norm(ring - y, axis=1))]


def test_taut_segment_slides_along_the_contact_plane():
    """A parent 3 mm below the contact plane, the child pushed onto it 10.8 mm away (the
    case of docs/ACCURACY.md): follow-the-leader would take the child back under the
    plane along the chord; contact_length puts it on the plane, at the length bound,
    at the nearest such point."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        u = np.cross(n, rng.normal(size=3))
        j = rng.normal(size=3) * 0.01
        y = j + 0.003 * n + 0.0104 * u / np.linalg.norm(u)  # the parent 3 mm under its plane
        go, *f = follow_leader(REST, TOL, *Q, *j, *y)
        assert go and n @ (np.array(f) - y) < -1e-4  # follow-the-leader leaves the plane
        go, *x = contact_length(REST, TOL, *Q, *j, *y, *n)
        x = np.array(x)
        assert go
        assert abs(n @ (x - y)) < 1e-12  # on the plane
        assert abs(np.linalg.norm(x - j) - REST * (1 + TOL)) < 1e-12  # at the bound
        np.testing.assert_allclose(x, _plane_circle_nearest(j, y, n, REST * (1 + TOL)), atol=1e-6)


def test_where_follow_the_leader_stays_outside_it_is_follow_the_leader():
    """A parent above the plane and a stretched child, or a child within its length:
    the plain length step. A child too near a parent above the plane is pushed away
    from it within the plane (follow-the-leader would push it under)."""
    n = np.array([0.0, 0.0, 1.0])
    j = np.array([0.0, 0.0, 0.002])  # above the plane z = 0
    for y in (
        np.array([0.009, 0.0, 0.0]),
        np.array([0.0035, 0.0, 0.0]),
        np.array([0.0, 0.0039, 0.0]),
    ):
        assert contact_length(REST, TOL, *Q, *j, *y, *n) == follow_leader(REST, TOL, *Q, *j, *y)
    go, *x = contact_length(REST, TOL, *Q, *j, 0.001, 0.0, 0.0, *n)
    lo = REST * (1 - TOL)
    assert go
    np.testing.assert_allclose(x, [math.sqrt(lo * lo - 0.002**2), 0.0, 0.0], atol=1e-12)


def test_a_parent_deeper_than_the_segment_gets_the_highest_point():
    """No point of the plane is within the bound of a parent 5 mm under it: the child
    goes straight up from the parent, the bound away."""
    n = np.array([0.0, 0.6, 0.8])
    j = np.array([0.01, 0.0, 0.0])
    y = j + 0.005 * n + np.array([0.007, 0.0, 0.0])
    go, *x = contact_length(REST, TOL, *Q, *j, *y, *n)
    assert go
    np.testing.assert_allclose(x, j + REST * (1 + TOL) * n, atol=1e-12)


def _slab(thickness: float):
    """A closed box 40 x 40 mm and ``thickness`` thick, its top face at z = 0."""
    lo, hi = np.array([-0.02, -0.02, -thickness]), np.array([0.02, 0.02, 0.0])
    v = np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)])
    faces = np.array([
        [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
        [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],
    ])  # fmt: skip
    return build_bsp_tree(v, faces)


@pytest.mark.parametrize("margin", [0.001, 0.004])
def test_bsp_push_leaves_by_the_face_the_segment_came_in_by(margin):
    """A vertex 2 mm into a 3 mm slab (an ear) from above, its parent 1 mm above: the
    cheapest way out is the bottom face, 1 mm away, which puts the vertex on the far
    side of the slab from its parent; with the parent the push goes back up through the
    top face, to ``margin`` above it, with the top's normal as the contact's; without
    one (NaN) it takes the cheapest way."""
    t = _slab(0.003)
    collider = (t.node_plane, t.node_front, t.node_back, t.cell_origin, t.cell_inv_size,
                t.cell_node, default_directions(), margin)  # fmt: skip
    v = (0.001, 0.002, -0.002)
    parent = (-0.002, 0.0, 0.001)
    pushed, moved, *x_n = _push_bsp(collider, _bsp_scratch(), *v, 0, *parent)
    x, n = np.array(x_n[:3]), np.array(x_n[3:])
    assert pushed
    np.testing.assert_allclose(x, [0.001, 0.002, margin], atol=1e-12)
    np.testing.assert_allclose(n, [0.0, 0.0, 1.0], atol=1e-12)
    assert moved == pytest.approx(0.002 + margin, abs=1e-12)
    pushed, moved, *x_n = _push_bsp(collider, _bsp_scratch(), *v, 0, *(math.nan,) * 3)
    assert pushed and x_n[2] == pytest.approx(-0.003 - margin, abs=1e-12)
    np.testing.assert_allclose(x_n[3:], [0.0, 0.0, -1.0], atol=1e-12)


def test_a_crease_takes_the_child_above_both_planes_at_its_length():
    """Two pushes of one vertex by two faces of a crease (a floor z = 0 and a wall x = 0,
    the margin 4 mm above each), the last push leaving it too far from its parent: the
    point nearest the push above both planes within the bound of the parent (against
    200,000 points of that set: no nearer one, to 1e-6 m); it lies at the bound."""
    j = np.array([0.008, 0.0, 0.0045])  # the parent above the floor's plane, off the wall's
    a, m = np.array([0.006, 0.0, 0.004]), np.array([0.0, 0.0, 1.0])  # the floor's plane
    y, n = np.array([0.004, 0.008, 0.002]), np.array([1.0, 0.0, 0.0])  # the wall's: x = 4 mm
    rest = 0.005
    bound = rest * (1 + TOL)
    x = np.array(contact_corner(rest, TOL, 0.004, *j, *y, *a, *m, *n))
    assert x[0] >= 0.004 - 1e-9 and x[2] >= 0.004 - 1e-9  # above both planes
    assert abs(np.linalg.norm(x - j) - bound) < 1e-9  # at the bound
    p = j + np.random.default_rng(3).uniform(-bound, bound, size=(200_000, 3))
    p = p[(np.linalg.norm(p - j, axis=1) <= bound) & (p[:, 0] >= 0.004) & (p[:, 2] >= 0.004)]
    assert np.linalg.norm(x - y) <= np.linalg.norm(p - y, axis=1).min() + 1e-6


def test_a_crease_too_narrow_for_both_margins_puts_the_child_between_the_surfaces():
    """A slot 6 mm wide between two walls (x = 0 and x = 6 mm, normals facing each other)
    with a margin of 4 mm: no point is 4 mm from both; the planes come down to the
    surfaces (here half-way) and the child ends between them, at its length."""
    j = np.array([0.003, 0.0, 0.0])  # the parent mid-slot
    a, m = np.array([0.004, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])  # 4 mm off x = 0
    y, n = np.array([0.002, 0.004, 0.0]), np.array([-1.0, 0.0, 0.0])  # 4 mm off x = 6 mm
    x = np.array(contact_corner(REST, TOL, 0.004, *j, *y, *a, *m, *n))
    # the planes lowered by half the margin meet: 2 mm or more from each wall
    assert 0.002 - 1e-9 <= x[0] <= 0.004 + 1e-9
    assert REST * (1 - TOL) - 1e-9 <= np.linalg.norm(x - j) <= REST * (1 + TOL) + 1e-9
