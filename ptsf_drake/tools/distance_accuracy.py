"""How exact each distance row is: errors against exact distances.

  python -m ptsf_drake.tools.distance_accuracy [--samples 300] [--seed 0]

For each pair (a robot geometry A posed at random near an obstacle B, the
true distance between 0.1 and 30 mm, and, for the exact rows, inside B
too) it measures, against an exact reference,

- ``exact row``: the project's point-to-polytope distance
  (``barriers/polytope.py``) at a ball's centre, minus its radius, the h of
  the rows ``scene_barriers`` gives a robot ball against a Convex, a Mesh
  (its hull) or a Box;
- ``SceneGraph pair``: ``ComputeSignedDistancePairClosestPoints(A, B)``,
  the ``SceneDistanceBarrier`` row's h;
- ``SceneGraph point``: ``ComputeSignedDistanceToPoint`` at the centre
  minus the radius.

The reference is computed two independent ways, and the table gives how
far they differ (``refs agree``): (1) Wolfe's active-set QP for the least
norm point of the Minkowski difference B - A (the convex hull of the
vertices' differences; a ball or a capsule as its centre or axis, minus the
radius), certified by its optimality condition; inside, qhull's deepest
face plane (scipy); (2) closed forms over features: a point's distance to
every triangle and edge of B's hull; a segment's as the least over its
points of that (convex along it: golden section); two polytopes' as the
least over every vertex of either against the other and every pair of
edges. Errors are ``row - reference`` in metres: positive overestimates
(the row believes the arm farther than it is).
"""

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    Box,
    Capsule,
    Convex,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    Mesh,
    ProximityProperties,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from scipy.spatial import ConvexHull

from ptsf_drake.barriers.polytope import ConvexPolytope, PolytopeStack, signed_distances

HULL_AXES_M = (0.12, 0.09, 0.07)
BALL_R_M = 0.04
CAPSULE = (0.03, 0.16)  # radius, length (m)
BOX_SIZE_M = (0.2, 0.14, 0.1)
RANGE_M = (1e-4, 0.03)


def wolfe_min_norm(W: np.ndarray) -> np.ndarray:
    """The least-norm point of conv(W) (rows of W), by Wolfe's method, exact
    to round-off: stops when ``c . c - min_w c . w <= 1e-13 max|w|^2``."""
    S, lam = [int(np.argmin(np.einsum("ij,ij->i", W, W)))], np.array([1.0])
    scale = float((W * W).sum(axis=1).max())
    for _ in range(200):
        c = lam @ W[S]
        j = int(np.argmin(W @ c))
        if c @ c - W[j] @ c <= 1e-13 * scale or j in S:
            return c
        S, lam = [*S, j], np.append(lam, 0.0)
        while True:
            G = W[S] @ W[S].T
            K = np.block([[G, np.ones((len(S), 1))], [np.ones((1, len(S))), 0]])
            a = np.linalg.lstsq(K, np.append(np.zeros(len(S)), 1.0), rcond=None)[0]
            a = a[: len(S)]
            if (a > 1e-14).all():
                lam = a
                break
            drop = a <= 1e-14
            theta = min(lam[drop] / (lam[drop] - a[drop]), default=1.0)
            lam = theta * a + (1 - theta) * lam
            keep = lam > 1e-14
            S, lam = [k for k, z in zip(S, keep, strict=True) if z], lam[keep]
    raise RuntimeError("Wolfe's method did not converge")


def qp_distance(VA: np.ndarray, VB: np.ndarray) -> float:
    """Reference 1: dist(conv VA, conv VB) outside (0 if they meet)."""
    W = (VB[None, :, :] - VA[:, None, :]).reshape(-1, 3)
    return float(np.linalg.norm(wolfe_min_norm(W)))


def plane_depth(VB: np.ndarray, x: np.ndarray) -> float:
    eq = ConvexHull(VB).equations
    return float((eq[:, :3] @ x + eq[:, 3]).max())


def _segment_segment(p0, p1, q0, q1) -> float:
    """The distance between two segments (closed form, clamped)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    c, b = d1 @ r, d1 @ d2
    den = a * e - b * b
    s = np.clip((b * f - c * e) / den, 0, 1) if den > 1e-14 * a * e else 0.0
    t = (b * s + f) / e
    if t < 0 or t > 1:
        t = np.clip(t, 0, 1)
        s = np.clip((t * b - c) / a, 0, 1)
    return float(np.linalg.norm(p0 + s * d1 - q0 - t * d2))


def feature_distance(A, B: ConvexPolytope) -> float:
    """Reference 2: closed forms over features (module docstring). ``A`` is
    a point (3,), a segment (2, 3) or a ConvexPolytope."""

    def point(x, P=B):
        return float(signed_distances(PolytopeStack([P]), np.atleast_2d(x))[0][0])

    if isinstance(A, ConvexPolytope):
        d = min(point(v) for v in A.vertices_m)
        d = min(d, *(point(w, A) for w in B.vertices_m))
        if d <= 0:
            return d  # they meet (not measured)
        for ea in A.vertices_m[A.edges]:
            for eb in B.vertices_m[B.edges]:
                d = min(d, _segment_segment(ea[0], ea[1], eb[0], eb[1]))
        return d
    A = np.asarray(A, float)
    if A.ndim == 1:
        return point(A)
    lo, hi, g = 0.0, 1.0, (math.sqrt(5) - 1) / 2
    f = lambda s: point(A[0] + s * (A[1] - A[0]))  # noqa: E731
    for _ in range(80):  # golden section: 0.618^80 ~ 1e-17
        m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
        lo, hi = (lo, m2) if f(m1) <= f(m2) else (m1, hi)
    return min(f(0.0), f(1.0), f(0.5 * (lo + hi)))


def outward(V):
    """qhull's triangles of V's hull, each ordered counter-clockwise seen
    from outside (a Mesh is read with its winding: qhull's is arbitrary)."""
    T = ConvexHull(V).simplices.copy()
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - V.mean(axis=0)) < 0
    T[inward] = T[inward][:, [0, 2, 1]]
    return T


def _hull_obj(folder: Path, rng) -> tuple[str, np.ndarray]:
    u = rng.normal(size=(14, 3))
    V = u / np.linalg.norm(u, axis=1, keepdims=True) * np.array(HULL_AXES_M)
    lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in V]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in outward(V)]
    path = folder / "hull14.obj"
    path.write_text("\n".join(lines) + "\n")
    return str(path), V


class _Scene:
    """A SceneGraph with one obstacle (anchored) and one moving geometry."""

    def __init__(self, obstacle, robot):
        sg = SceneGraph()
        self.source = sg.RegisterSource("accuracy")
        self.frame = sg.RegisterFrame(self.source, GeometryFrame("robot"))
        self.ids = []
        for frame, shape, name in ((None, obstacle, "B"), (self.frame, robot, "A")):
            instance = GeometryInstance(RigidTransform(), shape, name)
            instance.set_proximity_properties(ProximityProperties())
            if frame is None:
                gid = sg.RegisterAnchoredGeometry(self.source, instance)
            else:
                gid = sg.RegisterGeometry(self.source, frame, instance)
            self.ids.append(gid)
        self.sg = sg
        self.context = sg.CreateDefaultContext()
        self.inspector = sg.model_inspector()

    def query(self, X_WA):
        poses = FramePoseVector()
        poses.set_value(self.frame, X_WA)
        self.sg.get_source_pose_port(self.source).FixValue(self.context, poses)
        return self.sg.get_query_output_port().Eval(self.context)

    def hull(self, which: int) -> ConvexPolytope:
        gid = self.ids[which]
        shape = self.inspector.GetShape(gid)
        hull = None if isinstance(shape, Box) else self.inspector.GetConvexHull(gid)
        return ConvexPolytope.FromShape(shape, RigidTransform(), hull)


def _random_pose(rng, center, reach) -> RigidTransform:
    u = rng.normal(size=3)
    R = RotationMatrix(_quaternion(rng))
    return RigidTransform(R, center + u / np.linalg.norm(u) * rng.uniform(*reach))


def _quaternion(rng):
    from pydrake.common.eigen_geometry import Quaternion

    q = rng.normal(size=4)
    return Quaternion(q / np.linalg.norm(q))


def measure(kind: str, obstacle, scene: _Scene, samples: int, rng, inside: bool):
    """Rows of (method, errors, reference agreement) for one pair."""
    B = scene.hull(0)
    radius = 0.0
    robot = scene.inspector.GetShape(scene.ids[1])
    if isinstance(robot, Sphere | Capsule):
        radius = robot.radius()
    errors: dict[str, list] = {"exact row": [], "SceneGraph pair": []}
    if isinstance(robot, Sphere):
        errors["SceneGraph point"] = []
    agree = []
    reach = (0.0 if inside else 0.6 * B.bounding_radius_m, 1.6 * B.bounding_radius_m)
    tries = 0
    while len(agree) < samples and tries < 200 * samples:
        tries += 1
        X = _random_pose(rng, B.center_m, reach)
        if isinstance(robot, Sphere):
            A = X.translation()
            VA = A[None, :]
        elif isinstance(robot, Capsule):
            half = 0.5 * robot.length()
            A = np.array([X @ [0, 0, -half], X @ [0, 0, half]])
            VA = A
        else:
            A = scene.hull(1)
            A = ConvexPolytope(
                A.vertices_m @ X.rotation().matrix().T + X.translation(), A.triangles
            )
            VA = A.vertices_m
        ref2 = feature_distance(A, B) - radius
        if inside:
            if ref2 >= -radius or VA.shape[0] != 1:
                continue
            ref1 = plane_depth(B.vertices_m, VA[0]) - radius
        else:
            if not RANGE_M[0] < ref2 < RANGE_M[1]:
                continue
            ref1 = qp_distance(VA, B.vertices_m) - radius
            if not RANGE_M[0] < ref1 < RANGE_M[1]:
                continue  # they meet with no vertex inside (ref 2 cannot see it)
        agree.append(abs(ref1 - ref2))
        ref = ref1
        query = scene.query(X)
        if "SceneGraph point" in errors:
            (hit,) = [
                r
                for r in query.ComputeSignedDistanceToPoint(VA[0], 10.0)
                if r.id_G == scene.ids[0]
            ]
            errors["SceneGraph point"].append(hit.distance - radius - ref)
        if isinstance(robot, Sphere):
            d = signed_distances(PolytopeStack([B]), VA)[0][0]
            errors["exact row"].append(d - radius - ref)
        if not inside:
            r = query.ComputeSignedDistancePairClosestPoints(*scene.ids)
            errors["SceneGraph pair"].append(r.distance - ref)
    out = []
    for method, e in errors.items():
        if e:
            out.append(
                (
                    kind + (" (inside)" if inside else ""),
                    method,
                    np.array(e),
                    max(agree),
                )
            )
    return out


def _main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--samples", type=int, default=300, help="per pair")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.samples < 1:
        parser.error(f"--samples={args.samples} must be >= 1")
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as folder:
        obj, _ = _hull_obj(Path(folder), rng)
        pairs = [
            ("ball - Convex (14 vertices)", Convex(obj), Sphere(BALL_R_M)),
            ("ball - Mesh (its hull)", Mesh(obj), Sphere(BALL_R_M)),
            ("ball - Box", Box(*BOX_SIZE_M), Sphere(BALL_R_M)),
            ("capsule - Convex", Convex(obj), Capsule(*CAPSULE)),
            ("Box - Convex", Convex(obj), Box(*BOX_SIZE_M)),
            ("Convex - Convex", Convex(obj), Convex(obj, 0.7)),
        ]
        rows = []
        for kind, obstacle, robot in pairs:
            scene = _Scene(obstacle, robot)
            rows += measure(kind, obstacle, scene, args.samples, rng, inside=False)
            if isinstance(robot, Sphere):
                rows += measure(kind, obstacle, scene, args.samples // 3, rng, True)
    print(
        "| pair | h from | samples | max \\|error\\| (m) | largest over (m) | "
        "> 1e-6 m | refs agree (m) |"
    )
    print("|---|---|---|---|---|---|---|")
    for kind, method, e, agree in rows:
        over = max(float(e.max()), 0.0)
        print(
            f"| {kind} | {method} | {len(e)} | {np.abs(e).max():.1e} | "
            f"{over:.1e} | {100 * np.mean(np.abs(e) > 1e-6):.1f} % | {agree:.0e} |"
        )


if __name__ == "__main__":
    _main()
