"""The conic distance field: values from the formulas, exact gradients, deduplication, both directions."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.runtime.collision.penalty import PenaltyPlan, pair_penalty, psi


def _reference_xi(vertices, faces, pairs, sigma):
    """xi written directly from the formulas, one pair and one vertex at a time."""
    def frame(tri):
        a, b, c = tri
        n = np.cross(b - a, c - a)
        n = n / np.linalg.norm(n)
        # circumcentre: the point of the plane equidistant from the corners
        m = np.array([b - a, c - a, n])
        rhs = np.array([np.dot(b - a, b - a) / 2, np.dot(c - a, c - a) / 2, 0.0])
        centre = a + np.linalg.solve(m, rhs)
        return centre, n, np.linalg.norm(centre - a)

    def phi(v, tri):
        c, n, r = frame(tri)
        h = np.dot(v - c, n)
        if h >= sigma:
            return 0.0
        d = np.linalg.norm((v - c) - h * n) / (r * (1 - h / sigma))
        if d >= 1:
            return 0.0
        if h <= -sigma:
            p = -h + 1 - sigma
        else:
            p = -(1 - 2 * sigma) / (4 * sigma ** 2) * h ** 2 - h / (2 * sigma) + (3 - 2 * sigma) / 4
        return (1 - d) * p

    total = 0.0
    for i, r in pairs:
        ti, tr = vertices[faces[i]], vertices[faces[r]]
        total += sum(phi(v, tr) ** 2 for v in ti) + sum(phi(v, ti) ** 2 for v in tr)
    return total


def _crossing_mesh(seed: int):
    rng = np.random.default_rng(seed)
    # A small sheet (4 triangles sharing vertices) pierced by a second sheet.
    a = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, -0.5, 0]], float)
    b = np.array([[0.3, 0.3, -0.4], [0.5, 0.35, 0.3], [0.2, 0.6, 0.2], [0.6, 0.7, -0.2]], float)
    v = np.concatenate([a, b]) + rng.normal(0, 0.03, (9, 3))
    f = np.array([[0, 1, 2], [1, 3, 2], [0, 4, 1], [5, 6, 7], [6, 8, 7]])
    pairs = np.array([[0, 3], [1, 3], [0, 4], [1, 4], [2, 3]])
    return v, f, pairs


def test_psi_matches_its_pieces_and_is_c1():
    sigma = 0.3
    value, slope = psi(np.array([-sigma, sigma, -2.0, 0.0, 0.5]), sigma)
    assert value[0] == pytest.approx(1.0)
    assert value[1] == 0.0
    assert value[2] == pytest.approx(2.0 + 1.0 - sigma)
    assert value[3] == pytest.approx((3 - 2 * sigma) / 4)
    assert value[4] == 0.0
    eps = 1e-7
    left, _ = psi(np.array([-sigma - eps]), sigma)
    right, _ = psi(np.array([-sigma + eps]), sigma)
    assert (right - left)[0] / (2 * eps) == pytest.approx(-1.0, abs=1e-5)
    assert slope[0] == pytest.approx(-1.0)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_penalty_matches_the_formulas(seed, sigma):
    v, f, pairs = _crossing_mesh(seed)
    xi, _ = pair_penalty(v, f, pairs, sigma)
    ref = _reference_xi(v, f, pairs, sigma)
    assert ref > 0
    assert xi == pytest.approx(ref, rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_penalty_gradient_central_differences(seed):
    v, f, pairs = _crossing_mesh(seed)
    sigma = 0.25
    plan = PenaltyPlan(f, pairs)
    xi, g = plan.evaluate(v, sigma)
    num = np.zeros_like(v)
    eps = 1e-6
    for k in range(v.size):
        vp = v.copy().ravel()
        vm = v.copy().ravel()
        vp[k] += eps
        vm[k] -= eps
        num.ravel()[k] = (plan.evaluate(vp.reshape(v.shape), sigma, False)[0]
                          - plan.evaluate(vm.reshape(v.shape), sigma, False)[0]) / (2 * eps)
    assert np.linalg.norm(num - g) / np.linalg.norm(num) < 1e-6


def test_penalty_is_bidirectional_and_order_free():
    v, f, pairs = _crossing_mesh(0)
    sigma = 0.2
    xi, _ = pair_penalty(v, f, pairs, sigma)
    xi_swapped, _ = pair_penalty(v, f, pairs[:, ::-1], sigma)
    xi_shuffled, _ = pair_penalty(v, f, pairs[::-1], sigma)
    assert xi == pytest.approx(xi_swapped) == pytest.approx(xi_shuffled)
    # One direction alone is less than both.
    one = _reference_xi(v, f, pairs[:1], sigma)
    assert 0 < one < xi


def test_separated_faces_have_no_penalty_and_no_gradient():
    v, f, pairs = _crossing_mesh(0)
    v = v.copy()
    # Far to the side: outside every cone (behind a face the cone widens with depth, so moving along a
    # normal would not do).
    v[5:] += np.array([50.0, 0.0, 0.0])
    xi, g = pair_penalty(v, f, pairs, 0.2)
    assert xi == 0.0
    assert not np.any(g)


def test_empty_pair_set():
    v, f, _ = _crossing_mesh(0)
    xi, g = pair_penalty(v, f, np.zeros((0, 2), dtype=int), 0.2)
    assert xi == 0.0 and g.shape == v.shape and not np.any(g)
