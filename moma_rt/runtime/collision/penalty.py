"""The conic distance field penalty of Tzionas et al. (2016), written from its formulas, with its gradient.

For a receiver triangle with circumcentre ``c``, unit normal ``n`` and circumradius ``r``, and an intruder
vertex ``v`` (all lengths divided by the character's height, ``sigma`` a fraction of it)::

    h = (v - c) . n                       height above the receiver's plane (negative: behind it)
    d = |(v - c) - h n| / (r (1 - h / sigma))   radial distance inside the cone, 1 on its mantle
    psi(h) = -(1 - 2 sigma) / (4 sigma^2) h^2 - h / (2 sigma) + (3 - 2 sigma) / 4   for -sigma < h < sigma
           = -h + 1 - sigma                                                           for h <= -sigma
           = 0                                                                        for h >= sigma
    phi(v) = [d < 1] (1 - d) psi(h)

and the penalty of a set of colliding face pairs ``(i, r)`` is
``xi = sum_pairs sum_{v in i} phi_r(v)^2 + sum_{v in r} phi_i(v)^2`` (both directions).

The gradient is written out by hand (reverse mode) through the field and the receiver's circumcentre,
normal and radius, so it is exact wherever the field is differentiable; ``phi^2`` is C1 across the cone's
mantle and its apex plane (``phi`` is 0 there).
"""

from __future__ import annotations

import numpy as np

from ...vectors import cross, dot
from .parts import separable_joint_pairs






def psi(h: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The cone's height profile and its derivative. (...,) -> psi (...,), dpsi/dh (...,)"""
    h = np.asarray(h, dtype=np.float64)
    quad = -(1.0 - 2.0 * sigma) / (4.0 * sigma * sigma)
    inner = (h > -sigma) & (h < sigma)
    below = h <= -sigma
    value = np.where(inner, quad * h * h - h / (2.0 * sigma) + (3.0 - 2.0 * sigma) / 4.0,
                     np.where(below, -h + 1.0 - sigma, 0.0))
    slope = np.where(inner, 2.0 * quad * h - 1.0 / (2.0 * sigma), np.where(below, -1.0, 0.0))
    return value, slope


def receiver_frames(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> dict[str, np.ndarray]:
    """Circumcentre, unit normal and circumradius of triangles, with what their gradients need.

    Args:
        a, b, c: triangle corners. (N, 3) each

    Returns:
        dict with ``centre`` (N, 3), ``normal`` (N, 3), ``radius`` (N,) and intermediates.
    """
    u = b - a
    w = c - a
    big_n = cross(u, w)
    nn = dot(big_n, big_n)
    nl = np.sqrt(nn)
    uu = dot(u, u)
    ww = dot(w, w)
    m = uu[:, None] * w - ww[:, None] * u
    q = cross(m, big_n)
    ql = np.sqrt(dot(q, q))
    centre = a + q / (2.0 * nn)[:, None]
    radius = ql / (2.0 * nn)
    normal = big_n / nl[:, None]
    return dict(u=u, w=w, N=big_n, nn=nn, nl=nl, uu=uu, ww=ww, m=m, q=q, ql=ql, centre=centre,
                radius=radius, normal=normal)


def receiver_backward(fr: dict[str, np.ndarray], g_centre: np.ndarray, g_normal: np.ndarray,
                      g_radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gradients on the corners from gradients on centre (N, 3), normal (N, 3), radius (N,). -> 3 x (N, 3)"""
    u, w, big_n, nn, nl, m, q, ql = (fr[k] for k in ("u", "w", "N", "nn", "nl", "m", "q", "ql"))
    two_nn = 2.0 * nn
    # normal = N / |N|
    n = fr["normal"]
    g_big_n = (g_normal - dot(g_normal, n)[:, None] * n) / nl[:, None]
    # centre = a + q / (2 nn), radius = |q| / (2 nn)
    g_q = g_centre / two_nn[:, None] + (g_radius / (two_nn * np.maximum(ql, 1e-300)))[:, None] * q
    g_nn = -dot(g_centre, q) / (two_nn * nn) - g_radius * ql / (two_nn * nn)
    g_big_n = g_big_n + 2.0 * g_nn[:, None] * big_n
    # q = m x N
    g_m = cross(big_n, g_q)
    g_big_n = g_big_n + cross(g_q, m)
    # m = uu w - ww u
    g_w = fr["uu"][:, None] * g_m - 2.0 * dot(g_m, u)[:, None] * w
    g_u = -fr["ww"][:, None] * g_m + 2.0 * dot(g_m, w)[:, None] * u
    # N = u x w
    g_u = g_u + cross(w, g_big_n)
    g_w = g_w + cross(g_big_n, u)
    g_a = g_centre - g_u - g_w
    return g_a, g_u, g_w


def pair_penalty(vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray, sigma: float,
                 need_grad: bool = True) -> tuple[float, np.ndarray | None]:
    """The bidirectional conic penalty ``xi`` of colliding face pairs, and its gradient on the vertices.

    Args:
        vertices: posed vertices. (V, 3)
        faces: triangles. (F, 3)
        pairs: colliding face pairs. (P, 2)
        sigma: cone height (same units as ``vertices``).

    Returns:
        xi, and the gradient d xi / d vertices (V, 3) (None when ``need_grad`` is False).
    """
    plan = PenaltyPlan(faces, pairs)
    return plan.evaluate(vertices, sigma, need_grad)


class PenaltyPlan:
    """The index bookkeeping of one fixed pair set, built once per solve and evaluated many times.

    Vertices are addressed through a compact local numbering, so an evaluation touches only the vertices
    of the faces in the pairs. An (intruder vertex, receiver face) combination that several pairs share
    (a vertex belongs to several faces) is evaluated once and counted with its multiplicity, which gives
    exactly the sum over pairs of the formula.

    Attributes:
        vertex_ids: the mesh vertices involved. (S,) int
        num_pairs: pairs in the set.
        num_evaluations: distinct intruder-receiver combinations evaluated.
    """

    def __init__(self, faces: np.ndarray, pairs: np.ndarray, vertices: np.ndarray | None = None,
                 sigma: float | None = None, reach: float | None = None) -> None:
        faces = np.asarray(faces)
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        # Evaluation: corner k of face pairs[p, side] against receiver face pairs[p, 1 - side].
        intr = np.concatenate([pairs[:, 0], pairs[:, 1]])
        recv = np.repeat(np.concatenate([pairs[:, 1], pairs[:, 0]]), 3)
        vert = np.take(faces, intr, axis=0).reshape(-1)
        nf = faces.shape[0] if faces.size else 1
        combo, count = np.unique(vert * nf + recv, return_counts=True)
        vert, recv = combo // nf, combo % nf
        if vertices is not None and reach is not None and vert.size:
            keep = _within_reach(vertices, faces, vert, recv, sigma, reach)
            vert, recv, count = vert[keep], recv[keep], count[keep]
        recv_faces, recv_local = np.unique(recv, return_inverse=True)
        corner_ids = np.take(faces, recv_faces, axis=0)  # (R, 3) mesh vertex ids
        self.vertex_ids, local = np.unique(np.concatenate([vert, corner_ids.reshape(-1)]), return_inverse=True)
        n = vert.shape[0]
        self.eval_vertex = local[:n]
        self.receiver_corners = local[n:].reshape(-1, 3)  # (R, 3) local vertex ids
        self.eval_receiver = recv_local.reshape(-1)
        self.eval_count = count.astype(np.float64)
        self.receiver_corners_t = np.ascontiguousarray(self.receiver_corners.T)
        self.num_pairs = pairs.shape[0] if n else 0
        self.num_evaluations = n

    @classmethod
    def stack(cls, plans: list["PenaltyPlan"], sizes: list[int]) -> "PenaltyPlan":
        """One plan over the plans' local vertices laid end to end (``sizes[i]`` of plan ``i``): its xi is the
        sum of theirs (for :class:`~.batch.WindowBatch`; evaluate it with ``local=True``)."""
        out = stacked_indices(cls.__new__(cls), plans, sizes)
        out.eval_count = np.concatenate([p.eval_count for p in plans])
        out.receiver_corners_t = np.ascontiguousarray(out.receiver_corners.T)
        out.num_evaluations = sum(p.num_evaluations for p in plans)
        return out

    def evaluate(self, vertices: np.ndarray, sigma: float, need_grad: bool = True,
                 local: bool = False) -> tuple[float, np.ndarray | None]:
        """xi and its gradient. ``vertices`` is the full (V, 3) mesh, or (S, 3) when ``local``.

        The gradient has the shape of ``vertices``.
        """
        if self.num_pairs == 0:
            return 0.0, (np.zeros_like(vertices) if need_grad else None)
        x = vertices if local else vertices[self.vertex_ids]
        xi, g_local = self._evaluate_t(np.ascontiguousarray(x.T), sigma, need_grad)
        if not need_grad:
            return xi, None
        if local:
            return xi, g_local
        g = np.zeros_like(vertices)
        g[self.vertex_ids] = g_local
        return xi, g

    def _evaluate_t(self, xt: np.ndarray, sigma: float, need_grad: bool) -> tuple[float, np.ndarray | None]:
        """The same computation as :func:`receiver_frames`, the field of :func:`psi` and
        :func:`receiver_backward`, on component-major (3, N) arrays: every operation then runs on
        contiguous rows, about twice as fast as on (N, 3) arrays at these sizes."""
        rc = self.receiver_corners_t
        # np.take along axis 1 gathers 2-3x faster than fancy indexing x[:, idx] (same values).
        a = np.take(xt, rc[0], axis=1)
        u = np.take(xt, rc[1], axis=1) - a
        w = np.take(xt, rc[2], axis=1) - a
        big_n = _cross_t(u, w)
        nn = _dot_t(big_n, big_n)
        nl = np.sqrt(nn)
        uu = _dot_t(u, u)
        ww = _dot_t(w, w)
        m = uu * w - ww * u
        q = _cross_t(m, big_n)
        ql = np.sqrt(_dot_t(q, q))
        two_nn = 2.0 * nn
        centre = a + q / two_nn
        radius = ql / two_nn
        normal = big_n / nl
        r = self.eval_receiver
        c_e, n_e, rad_e = np.take(centre, r, axis=1), np.take(normal, r, axis=1), radius[r]
        e = np.take(xt, self.eval_vertex, axis=1) - c_e
        h = _dot_t(e, n_e)
        rad = e - h * n_e
        rl = np.sqrt(_dot_t(rad, rad))
        s = 1.0 - h / sigma
        inside_cone = s > 0.0
        s_safe = np.where(inside_cone, s, 1.0)
        denom = rad_e * s_safe
        d = rl / denom
        # Most evaluations lie outside their cone (a tenth are inside on Xbot's hands in its hips): the field
        # and the backward pass run on the active ones only, in their order, so the sums are the same.
        k = np.flatnonzero(inside_cone & (d < 1.0))
        nrec = rc.shape[1]
        ns = xt.shape[1]
        ps, dps = psi(h[k], sigma)
        d_k = d[k]
        phi = np.zeros(h.shape[0])
        phi[k] = (1.0 - d_k) * ps
        cnt = self.eval_count
        xi = float(np.dot(phi * cnt, phi))
        if not need_grad:
            return xi, None
        if k.size == 0:
            return xi, np.zeros((ns, 3))
        phi_k, r_k = phi[k], r[k]
        n_k, e_k, rad_k = np.take(n_e, k, axis=1), np.take(e, k, axis=1), np.take(rad, k, axis=1)
        g_phi = 2.0 * phi_k * cnt[k]
        g_d = -g_phi * ps
        g_h = g_phi * (1.0 - d_k) * dps + g_d * d_k / (s_safe[k] * sigma)
        g_rl = g_d / denom[k]
        g_radius_e = -g_d * d_k / rad_e[k]
        g_rad = (g_rl / np.maximum(rl[k], 1e-300)) * rad_k
        g_h = g_h - _dot_t(g_rad, n_k)
        g_e = g_rad + g_h * n_k
        g_normal_e = -h[k] * g_rad + g_h * e_k
        g_centre = _scatter_t(r_k, -g_e, nrec)
        g_normal = _scatter_t(r_k, g_normal_e, nrec)
        g_radius = np.bincount(r_k, weights=g_radius_e, minlength=nrec)
        # Back through normal = N / |N|, centre = a + q / (2 nn), radius = |q| / (2 nn).
        g_big_n = (g_normal - _dot_t(g_normal, normal) * normal) / nl
        g_q = g_centre / two_nn + (g_radius / (two_nn * np.maximum(ql, 1e-300))) * q
        g_nn = -_dot_t(g_centre, q) / (two_nn * nn) - g_radius * ql / (two_nn * nn)
        g_big_n = g_big_n + 2.0 * g_nn * big_n
        g_m = _cross_t(big_n, g_q)
        g_big_n = g_big_n + _cross_t(g_q, m)
        g_w = uu * g_m - 2.0 * _dot_t(g_m, u) * w + _cross_t(g_big_n, u)
        g_u = -ww * g_m + 2.0 * _dot_t(g_m, w) * u + _cross_t(w, g_big_n)
        g_a = g_centre - g_u - g_w
        idx = np.concatenate([self.eval_vertex[k], self.receiver_corners_t.reshape(-1)])
        vals = np.concatenate([g_e, g_a, g_u, g_w], axis=1)
        out = np.empty((ns, 3))
        for k in range(3):
            out[:, k] = np.bincount(idx, weights=vals[k], minlength=ns)
        return xi, out


def stacked_indices(out, plans: list, sizes: list[int]):
    """Set ``out``'s index arrays (``vertex_ids``, ``eval_vertex``, ``receiver_corners``, ``eval_receiver``,
    ``num_pairs``) to those of ``plans`` laid end to end, plan ``i`` over ``sizes[i]`` local vertices: the
    bookkeeping :class:`PenaltyPlan` and ``VertexPlan`` share. -> out"""
    v_off, r_off = _offsets(sizes), _offsets([p.receiver_corners.shape[0] for p in plans])
    out.vertex_ids = np.arange(int(sum(sizes)))
    out.eval_vertex = np.concatenate([p.eval_vertex + o for p, o in zip(plans, v_off)])
    out.receiver_corners = np.concatenate([p.receiver_corners + o for p, o in zip(plans, v_off)])
    out.eval_receiver = np.concatenate([p.eval_receiver + o for p, o in zip(plans, r_off)])
    out.num_pairs = sum(p.num_pairs for p in plans)
    return out


def _offsets(sizes) -> np.ndarray:
    """Start of each of consecutive blocks of ``sizes``. (k,) -> (k,)"""
    return np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64) if len(sizes) else np.zeros(0, np.int64)


def _dot_t(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross_t(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a[1] * b[2], a[2] * b[1], out=out[0])
    np.subtract(a[2] * b[0], a[0] * b[2], out=out[1])
    np.subtract(a[0] * b[1], a[1] * b[0], out=out[2])
    return out


def _scatter_t(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Column sums of component-major ``values`` (3, N) grouped by ``index`` (N,). -> (3, size)"""
    out = np.empty((3, size))
    for k in range(3):
        out[k] = np.bincount(index, weights=values[k], minlength=size)
    return out


def _within_reach(vertices: np.ndarray, faces: np.ndarray, vert: np.ndarray, recv: np.ndarray, sigma: float,
                  reach: float) -> np.ndarray:
    """Evaluations whose vertex is within ``reach`` of its receiver's cone now. (E,) bool

    A vertex farther than that cannot enter the cone in one solve unless it moves more than ``reach``;
    if it does, the next detection sees the collision.
    """
    t = np.take(vertices, np.take(faces, recv, axis=0), axis=0)
    fr = receiver_frames(t[:, 0], t[:, 1], t[:, 2])
    e = np.take(vertices, vert, axis=0) - fr["centre"]
    h = dot(e, fr["normal"])
    rl = np.sqrt(np.maximum(dot(e, e) - h * h, 0.0))
    cone = fr["radius"] * (1.0 + np.maximum(-h, 0.0) / sigma)
    return (h < sigma + reach) & (rl < cone + reach)


def _scatter(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Row sums of ``values`` (N, 3) grouped by ``index`` (N,). -> (size, 3)"""
    out = np.empty((size, 3))
    for k in range(3):
        out[:, k] = np.bincount(index, weights=values[:, k], minlength=size)
    return out


def separable_hits(cand: np.ndarray, hit: np.ndarray, face_joint: np.ndarray, separable: np.ndarray):
    """Candidate face pairs the variables can separate (pairs moving rigidly together cannot be, so they are
    left out), with the number of hits among them and among all. (P, 2), (P,) -> (P', 2), (P',), int, int"""
    total = int(np.count_nonzero(hit))
    movable = separable[face_joint[cand[:, 0]], face_joint[cand[:, 1]]]
    cand, hit = cand[movable], hit[movable]
    return cand, hit, int(np.count_nonzero(hit)), total


class FaceObjective:
    """The face-based penalty of the optimizer: conic fields on both faces of each pair in its pair set.

    The pair set is chosen by ``pair_set``: "colliding" is the intersecting pairs only, literally;
    "near" (default) adds every box-overlapping pair of the joint pairs that collide. With the colliding
    pairs alone the solver slides the surfaces sideways out of the narrow cones into intersections of
    faces the set does not hold (measured: re-detection after a solve found as many pairs as before, all
    of them new); the near pairs cover the contact region, so the only way out is apart.

    Args:
        model: the character's ``CollisionModel``.
        sigma: cone height, a fraction of the height.
        pair_set: "near" or "colliding" (validated by the optimizer's settings).
        variable: the variable joints; pairs no variable can separate are left out. (n,) or None
        reach: field evaluations whose vertex is farther than ``reach * sigma`` from its receiver's cone
            at detection are left out (None keeps all).
    """

    def __init__(self, model, sigma: float, pair_set: str = "near", variable: np.ndarray | None = None,
                 reach: float | None = 0.5) -> None:
        self.model = model
        self.separable = separable_joint_pairs(model.character.skeleton, variable)
        self.sigma = sigma
        self.pair_set = pair_set
        self.normaliser = float(model.num_faces)
        self.reach = None if reach is None else reach * sigma

    def detect(self, vertices: np.ndarray) -> tuple[np.ndarray, int, int]:
        """The penalty pairs at ``vertices`` (P, 2), the number of colliding pairs the variables can
        separate, and the number of all penalised colliding pairs."""
        return self.select(*self.model.detect(vertices), vertices)

    def select(self, cand: np.ndarray, hit: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, int, int]:
        """:meth:`detect` from a detection already made (``CollisionModel.detect``'s candidates and hits)."""
        cand, hit, count, total = separable_hits(cand, hit, self.model.face_joint, self.separable)
        if self.pair_set == "colliding" or count == 0:
            return cand[hit], count, total
        g = self.model.num_units
        part = self.model.face_unit
        key = part[cand[:, 0]] * g + part[cand[:, 1]]
        near = np.isin(key, np.unique(key[hit]))
        return cand[near], count, total

    def plan(self, pairs: np.ndarray, vertices: np.ndarray | None = None) -> PenaltyPlan:
        return PenaltyPlan(self.model.faces, pairs, vertices, self.sigma, self.reach)

    def evaluate(self, plan: PenaltyPlan, points: np.ndarray, need_grad: bool = True):
        return plan.evaluate(points, self.sigma, need_grad, local=True)
