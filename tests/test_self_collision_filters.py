"""Self-collision pairs under geometry-level collision filters.

A pair of control points on two bodies stands for every pair of their
bodies' geometries: it is dropped only when the collision filters exclude
all of them. One geometry pair filtered leaves the row (the others can
still touch); a sphere per geometry loses exactly the filtered pair.
"""

import pytest
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
from pydrake.systems.framework import DiagramBuilder

from ptsf_drake import (
    ConfigurationError,
    ControlPoint,
    SelfCollisionBarrier,
    scene_barriers,
)
from ptsf_drake.baxter.model import AddBaxterPlantSceneGraph
from ptsf_drake.tools.scale_bench import AddArmSpheres

HAND = ControlPoint("right_hand", (0.0, 0.02, 0.12))
ELBOW = ControlPoint("right_upper_elbow", (0.01, 0.0, 0.1))


def _scene(filtered):
    """Baxter with the arm's spheres; ``filtered(plant)``: the pairs of
    geometry sets to exclude."""
    builder = DiagramBuilder()
    plant, scene_graph = AddBaxterPlantSceneGraph(builder, 1e-3)
    AddArmSpheres(plant)
    plant.Finalize()
    manager = scene_graph.collision_filter_manager()
    for a, b in filtered(plant):
        manager.Apply(
            CollisionFilterDeclaration().ExcludeBetween(GeometrySet(a), GeometrySet(b))
        )
    return plant, scene_graph


def _geometries(plant, link):
    return plant.GetCollisionGeometriesForBody(plant.GetBodyByName(link))


def _pairs(plant, scene_graph, **kwargs):
    rows = scene_barriers(
        plant,
        scene_graph,
        robot_instances=plant.GetModelInstanceByName("baxter_right_arm"),
        self_collision=True,
        **kwargs,
    )
    return {b.label for b in rows if isinstance(b, SelfCollisionBarrier)}


def test_a_point_pair_stays_unless_every_geometry_pair_is_filtered():
    points = [(HAND, 0.04), (ELBOW, 0.06)]
    pair = "right_hand|right_upper_elbow"
    plant, sg = _scene(lambda p: [])
    hand, elbow = (
        _geometries(plant, "right_hand"),
        _geometries(plant, "right_upper_elbow"),
    )
    assert len(hand) >= 2 and len(elbow) >= 2  # several geometry pairs
    assert _pairs(plant, sg, control_points=points) == {pair}
    # One geometry pair filtered: the others can still touch; the row stays.
    plant, sg = _scene(
        lambda p: [
            (_geometries(p, "right_hand")[:1], _geometries(p, "right_upper_elbow")[:1])
        ]
    )
    assert _pairs(plant, sg, control_points=points) == {pair}
    # All but one filtered: still a row.
    plant, sg = _scene(
        lambda p: [
            (_geometries(p, "right_hand"), _geometries(p, "right_upper_elbow")[1:]),
            (_geometries(p, "right_hand")[1:], _geometries(p, "right_upper_elbow")[:1]),
        ]
    )
    assert _pairs(plant, sg, control_points=points) == {pair}
    # Every geometry pair filtered: no row (and so no row at all here).
    plant, sg = _scene(
        lambda p: [(_geometries(p, "right_hand"), _geometries(p, "right_upper_elbow"))]
    )
    with pytest.raises(ConfigurationError, match="no self-collision pair"):
        _pairs(plant, sg, control_points=points)


def test_a_sphere_per_geometry_loses_exactly_the_filtered_pair():
    plant, sg = _scene(lambda p: [])
    every = _pairs(plant, sg)
    hand, elbow = (
        _geometries(plant, "right_hand"),
        _geometries(plant, "right_upper_elbow"),
    )
    inspector = sg.model_inspector()
    name = lambda g: inspector.GetName(g)  # noqa: E731
    plant, sg = _scene(
        lambda p: [
            (_geometries(p, "right_hand")[:1], _geometries(p, "right_upper_elbow")[:1])
        ]
    )
    got = _pairs(plant, sg)
    gone = every - got
    assert got <= every and len(gone) == 1
    (label,) = gone
    assert {s.split("::")[-1] for s in label.split("|")} == {
        name(hand[0]).split("::")[-1],
        name(elbow[0]).split("::")[-1],
    }
