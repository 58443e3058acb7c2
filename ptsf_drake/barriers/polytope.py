r"""The exact signed distance of a point to a convex polytope, and its rows.

A convex polytope P (a ``Convex`` or a ``Mesh``'s convex hull, a ``Box``) is
held both ways: its boundary as triangles (V-side) and its face planes
``n_f . x <= o_f`` (H-side). The signed distance of a point x is

.. math:: d(x) = \begin{cases}
             \min_{y \in \partial P} |x - y| & x \notin P \\
             \max_f (n_f . x - o_f) & x \in P \quad (\le 0)
          \end{cases}

Outside, the closest boundary point lies in a face's interior (then it is
x's projection on that face's plane, inside one of its triangles) or on an
edge (a vertex being an edge's end), so the minimum over every triangle
whose plane projection of x falls inside it, and over every edge, is exact:
each candidate is the distance to a real point of the boundary. Inside, the
depth is the nearest face plane's distance. Both are closed forms (no
iteration), evaluated for many (point, polytope) pairs at once.

**Gradient and Hessian.** Outside, ``dd/dx = n = (x - c) / d`` (c the closest
point), a unit vector; ``d2d/dx2 = (I - n n' - e e') / d`` where c is inside
an edge of direction e, ``(I - n n') / d`` at a vertex and 0 on a face
(d is C1 outside, its Hessian bounded by 1/d and jumping where the closest
feature changes). Inside, the gradient is the deepest face's normal and the
Hessian 0 (d has kinks where two faces are equally near).

**Convex and 1-Lipschitz.** The signed distance to a convex set is convex
and ``|d(x) - d(y)| <= |x - y|``: for any subgradient g of d at p(0) along a
motion p(s), ``d(p(s)) >= d(p(0)) + g . (p(s) - p(0))``, which gives the
sampled-data bound with ``|dh/dp| = 1`` and no second derivative of d
(``docs/velocity.md``, V9): a row's curvature bound is its control point's
chain bound (V2) alone, inside and outside, across every feature switch.

**A robot sphere.** A ball of radius r at a control point p is at signed
distance ``d(p) - r`` from P on both sides (the translation that separates
or joins them), which is :meth:`PolytopeBarrier.inflated`'s h.
"""

import numpy as np
from pydrake.geometry import Box, PolygonSurfaceMesh
from pydrake.math import RigidTransform

from ptsf_drake.barriers.base import Barrier, ShapeRows, row_products
from ptsf_drake.checks import as_nonnegative
from ptsf_drake.errors import ConfigurationError

_TINY_M = 1e-12
"""Below this distance outside, the normal is the nearest face's (x - c is
round-off)."""


def _box_hull(box: Box):
    """(vertices, triangles) of a Box centred at its frame's origin."""
    a = 0.5 * np.array([box.width(), box.depth(), box.height()])
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
    V = signs * a
    # Two triangles per face, vertex index = 4 i' + 2 j' + k' (0: -, 1: +).
    quads = [
        (0, 1, 3, 2),  # x = -a
        (4, 6, 7, 5),  # x = +a
        (0, 4, 5, 1),  # y = -a
        (2, 3, 7, 6),  # y = +a
        (0, 2, 6, 4),  # z = -a
        (1, 5, 7, 3),  # z = +a
    ]
    T = [t for a_, b, c, d in quads for t in ((a_, b, c), (a_, c, d))]
    return V, np.array(T)


def _mesh_hull(mesh: PolygonSurfaceMesh):
    """(vertices, triangles) of a PolygonSurfaceMesh (its polygons fanned)."""
    V = np.array([mesh.vertex(i) for i in range(mesh.num_vertices())])
    T = []
    for f in range(mesh.num_faces()):
        poly = mesh.element(f)
        idx = [poly.vertex(k) for k in range(poly.num_vertices())]
        T += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    return V, np.array(T)


class ConvexPolytope:
    """A convex polytope in the world: vertices, boundary triangles, edges
    and outward face planes.

    Args:
        vertices_m: (V, 3) the vertices (every one on the hull).
        triangles: (T, 3) vertex indices of a triangulation of the boundary.

    Raises:
        ConfigurationError: fewer than 4 vertices, a degenerate triangle,
            or a vertex outside a face plane (not convex, by more than
            1e-9 of its size).
    """

    def __init__(self, vertices_m, triangles):
        V = np.array(vertices_m, dtype=float)
        T = np.array(triangles, dtype=int)
        if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4 or not np.isfinite(V).all():
            raise ConfigurationError(
                f"vertices_m of shape {V.shape} must be (V >= 4, 3) finite numbers"
            )
        if T.ndim != 2 or T.shape[1] != 3 or T.min() < 0 or T.max() >= len(V):
            raise ConfigurationError(
                f"triangles of shape {T.shape} must be (T, 3) indices into the "
                f"{len(V)} vertices"
            )
        a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1)
        size = float(np.ptp(V, axis=0).max())
        if not (norm > 1e-12 * size * size).all():
            raise ConfigurationError("a triangle of the polytope has no area")
        n /= norm[:, None]
        # Outward: the centroid is inside every face plane.
        flip = np.einsum("ij,ij->i", n, a - V.mean(axis=0)) < 0
        n[flip] *= -1
        T[flip] = T[flip][:, [0, 2, 1]]
        o = np.einsum("ij,ij->i", n, V[T[:, 0]])
        if (V @ n.T - o).max() > 1e-9 * size:
            raise ConfigurationError(
                "the polytope is not convex: a vertex is outside a face plane "
                f"by {(V @ n.T - o).max():.3g} m"
            )
        edges = np.unique(
            np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1),
            axis=0,
        )
        self.vertices_m = V
        self.triangles = T
        self.normals = n
        self.offsets_m = o
        self.edges = edges
        self.center_m = 0.5 * (V.min(axis=0) + V.max(axis=0))
        self.bounding_radius_m = float(np.linalg.norm(V - self.center_m, axis=1).max())

    @staticmethod
    def FromShape(shape, X_WG: RigidTransform, hull: PolygonSurfaceMesh | None = None):
        """The polytope of a ``Box``, or of a ``Convex``/``Mesh`` given its
        convex hull in its frame G (``SceneGraphInspector.GetConvexHull``),
        posed at ``X_WG``."""
        if isinstance(shape, Box):
            V, T = _box_hull(shape)
        elif hull is not None:
            V, T = _mesh_hull(hull)
        else:
            raise ConfigurationError(
                f"shape={shape!r}: a Box, or a Convex or Mesh with its hull"
            )
        R, p = X_WG.rotation().matrix(), X_WG.translation()
        return ConvexPolytope(V @ R.T + p, T)


# ---- the distance of many (point, polytope) pairs ---------------------------------


class PolytopeStack:
    """Polytopes stacked for many rows at once: row i's triangles, edges and
    planes, padded to common counts by repeating its own (a repeated
    feature changes no min or max)."""

    def __init__(self, polytopes):
        self.polytopes = list(polytopes)

        def padded(arrays):
            size = max(len(x) for x in arrays)
            return np.array([np.resize(x, (size, *x.shape[1:])) for x in arrays])

        tri = padded([P.vertices_m[P.triangles] for P in self.polytopes])  # (M,T,3,3)
        n = padded([P.normals for P in self.polytopes])  # (M,T,3)
        M, T = n.shape[:2]
        # A point projects inside triangle (a0, a1, a2) iff it is on the inner
        # side of its three edges: m_k . x >= m_k . a_k, m_k = n x (a_k+1 - a_k).
        m = np.cross(n[:, :, None, :], np.roll(tri, -1, axis=2) - tri)
        # One matrix per row: the T face normals, then the T normals of each
        # triangle's first, second and third edge (edge-major).
        m_o = np.einsum("mtkj,mtkj->mtk", m, tri)
        self.planes = np.ascontiguousarray(
            np.concatenate([n, m.transpose(0, 2, 1, 3).reshape(M, 3 * T, 3)], axis=1)
        )  # (M, 4T, 3)
        self.plane_o = padded([P.offsets_m for P in self.polytopes])  # (M,T)
        self.planes_o = np.concatenate(
            [self.plane_o, m_o.transpose(0, 2, 1).reshape(M, 3 * T)], axis=1
        )
        self.T = T
        seg = padded([P.vertices_m[P.edges] for P in self.polytopes])  # (M,E,2,3)
        self.e0 = np.ascontiguousarray(seg[:, :, 0])
        self.e = np.ascontiguousarray(seg[:, :, 1] - seg[:, :, 0])
        self.ee = np.einsum("mek,mek->me", self.e, self.e)
        self.e_over_ee = self.e / self.ee[..., None]

    def plane_n_at(self, rows, faces):
        """The outward normals of faces ``faces[i]`` of rows ``rows[i]``."""
        return self.planes[rows, faces]


def signed_distances(stack: PolytopeStack, x: np.ndarray, hessian: bool = True):
    """Signed distance, unit gradient and Hessian of points ``x`` (M, 3) to
    the stack's polytopes (row i: ``x[i]`` and polytope i), all exact.

    Returns:
        (d (M,), n (M, 3), H (M, 3, 3)); H is None unless ``hessian``.
    """
    x = np.asarray(x, dtype=float)
    rows = np.arange(len(x))
    T = stack.T
    # Every face plane and every triangle's edge planes, in one product: the
    # depth inside (H-side), the height and the inside-a-face test outside.
    w = (stack.planes @ x[:, :, None])[:, :, 0] - stack.planes_o
    s = w[:, :T]
    d = s.max(axis=1)
    out = d > 0
    every_out = bool(out.all())  # then no deepest face is needed
    n = None if every_out else stack.plane_n_at(rows, np.argmax(s, axis=1))
    if not out.any():
        return d, n, (np.zeros((len(x), 3, 3)) if hessian else None)
    # Outside: the nearest face interior or edge point (V-side).
    inside = np.minimum(np.minimum(w[:, T : 2 * T], w[:, 2 * T : 3 * T]), w[:, 3 * T :])
    face = np.where(inside >= 0, s * s, np.inf)  # squared distances from here
    ex = x[:, None, :] - stack.e0
    t = np.einsum("mek,mek->me", ex, stack.e_over_ee)
    np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)
    gap = ex - t[..., None] * stack.e
    edge = np.einsum("mek,mek->me", gap, gap)
    kf, ke = np.argmin(face, axis=1), np.argmin(edge, axis=1)
    df, de = face[rows, kf], edge[rows, ke]
    on_face = df <= de
    dist = np.sqrt(np.where(on_face, df, de))
    safe = np.maximum(dist, _TINY_M)
    # The gradient: the face's normal, or from the edge point.
    g = np.where(
        on_face[:, None], stack.plane_n_at(rows, kf), gap[rows, ke] / safe[:, None]
    )
    tiny = dist < _TINY_M
    if tiny.any():
        if n is None:
            n = stack.plane_n_at(rows, np.argmax(s, axis=1))
        g[tiny] = n[tiny]
    if every_out:
        d, n = dist, g
    else:
        d = np.where(out, dist, d)
        n = np.where(out[:, None], g, n)
    if not hessian:
        return d, n, None
    # The Hessian: 0 on a face, (I - g g' [- u u']) / d at a vertex [an edge].
    H = np.eye(3) - g[:, :, None] * g[:, None, :]
    te = t[rows, ke]
    interior = ((te > 0) & (te < 1)) / np.sqrt(stack.ee[rows, ke])
    u = stack.e[rows, ke] * interior[:, None]  # the unit edge, or 0 at a vertex
    H -= u[:, :, None] * u[:, None, :]
    H /= safe[:, None, None]
    H[on_face | tiny | ~out] = 0.0
    return d, n, H


# ---- the shape and its rows --------------------------------------------------------


class PolytopeBarrier(Barrier):
    """``h(p) = d(p) - clearance``: p at least ``clearance_m`` (a robot
    sphere's radius, plus a margin) from a convex polytope, by its exact
    signed distance d (module docstring).

    Args:
        polytope: a :class:`ConvexPolytope` in the world.
        clearance_m: the least distance allowed (>= 0).
        name: a label.

    Its h is in metres, convex and 1-Lipschitz: ``|dh/dp| = 1`` where h is
    differentiable (a subgradient's norm <= 1 everywhere), so the curvature
    bound of a row is its point's chain bound (V2, V9). h is C1 outside and
    its Hessian jumps where the closest feature changes; inside it has kinks.
    """

    h_unit = "m"

    def __init__(self, polytope: ConvexPolytope, clearance_m: float = 0.0, *, name=""):
        if not isinstance(polytope, ConvexPolytope):
            raise ConfigurationError(f"polytope={polytope!r} must be a ConvexPolytope")
        self.polytope = polytope
        self.clearance_m = as_nonnegative(clearance_m, "clearance_m")
        self.name = name or "polytope"
        self._stack = PolytopeStack([polytope])

    def __repr__(self):
        P = self.polytope
        return (
            f"PolytopeBarrier({len(P.vertices_m)} vertices, {len(P.triangles)} "
            f"triangles, clearance_m={self.clearance_m:g}, name={self.name!r})"
        )

    def _eval(self, p):
        d, n, H = signed_distances(self._stack, np.asarray(p, float).reshape(1, 3))
        return float(d[0]), n[0], H[0]

    def value(self, p):
        return self._eval(p)[0] - self.clearance_m

    def gradient(self, p):
        return self._eval(p)[1]

    def hessian(self, p):
        return self._eval(p)[2]

    def distance(self, p):
        return self.value(p)

    def fill_row(self, b, p, K):
        d, n, H = self._eval(p)
        row = n @ K
        b[:] = row[:-2]
        jv = K[:, -1]
        return d - self.clearance_m, float(row[-1]), float(row[-2] + jv @ H @ jv)

    def gradient_bound(self, center_m, radius_m) -> float:
        """max |dh/dp| over any ball: 1 (a distance to a convex set)."""
        return 1.0

    def inflated(self, radius_m: float) -> "PolytopeBarrier":
        r = as_nonnegative(radius_m, "radius_m")
        return PolytopeBarrier(self.polytope, self.clearance_m + r, name=self.name)


class PolytopeRows(ShapeRows):
    """Every (point, polytope) row of a block at once (:func:`signed_distances`
    over the stacked polytopes)."""

    def __init__(self, shapes):
        super().__init__(shapes)
        self._stack = PolytopeStack([s.polytope for s in self.shapes])
        self._clearance = np.array([s.clearance_m for s in self.shapes])

    def evaluate(self, p, K, b):
        jv = K[:, :, -1]
        moving = bool(jv.any())  # at v = 0 (the velocity filter) no Hessian
        d, n, H = signed_distances(self._stack, p, hessian=moving)
        out = row_products(n, K)
        b[:] = out[:, :-2]
        drift = out[:, -2]
        if moving:
            drift = drift + np.einsum("mi,mij,mj->m", jv, H, jv)
        return d - self._clearance, out[:, -1], drift

    def values(self, p, K, b):
        return signed_distances(self._stack, p, hessian=False)[0] - self._clearance


PolytopeBarrier.block_type = PolytopeRows

__all__ = [
    "ConvexPolytope",
    "PolytopeBarrier",
    "PolytopeRows",
    "PolytopeStack",
    "signed_distances",
]
