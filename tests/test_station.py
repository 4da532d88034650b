"""The station: one diagram from camera to lifted object; the robot plans only with what it perceived."""

import numpy as np
import pytest

from drake_grasp.execution.ik_filter import PlanningScene
from drake_grasp.execution.world_model import estimate_world
from drake_grasp.scenario import ObjectPlacement, load_scenario
from drake_grasp.station import build_station, observe, run_report, run_station


def _scenario(*placements, seed=0):
    scenario = load_scenario()
    scenario.objects = list(placements)
    scenario.seed = seed
    return scenario


MUG = ObjectPlacement(model="mug_tall", x=0.66, y=-0.04, yaw=0.5)


def _upstream(diagram, system) -> set[tuple[str, str, str]]:
    """(consumer, producer, output port) of every connection feeding ``system``, directly or through other
    systems; the walk stops at the plant and the scene graph (the world itself)."""
    by_name = {s.get_name(): s for s in diagram.GetSystems()}
    connections = {(s.get_name(), int(i)): (o.get_name(), int(j))
                   for (s, i), (o, j) in diagram.connection_map().items()}
    feeds, stack, visited = set(), [system.get_name()], set()
    while stack:
        name = stack.pop()
        if name in visited:
            continue
        visited.add(name)
        for i in range(by_name[name].num_input_ports()):
            source = connections.get((name, i))
            if source is None:
                continue
            feeds.add((name, source[0], by_name[source[0]].get_output_port(source[1]).get_name()))
            if source[0] not in ("plant", "scene_graph"):
                stack.append(source[0])
    return feeds


@pytest.mark.parametrize("condition", ["database", "novel"])
def test_the_ik_filter_sees_the_world_only_through_the_camera(condition):
    """Walk the diagram upstream from the IK filter: the plant reaches it only as rendered geometry (the
    camera's query port) and the PR2's own state (where the arm is), never as object poses or states."""
    station = build_station(_scenario(MUG), planner="collaborative", condition=condition)
    feeds = _upstream(station.diagram, station.ik_filter)
    from_plant = {(consumer, port) for consumer, producer, port in feeds if producer == "plant"}
    # The arm's own joint positions, and the torso's pose for the head camera's extrinsics (its kinematics).
    assert from_plant == {("arm_position", "pr2_state"), ("head_camera_pose", "body_poses")}, from_plant
    assert ("head_camera", "scene_graph", "query") in feeds  # the objects only as rendered by the camera
    producers = {producer for _, producer, _ in feeds}
    assert {"segmenter", "recognizer", "world_model", "collaborative_planner", "cluster_planner"} <= producers
    assert "outcome_monitor" not in producers  # the judge reads the truth, the robot does not


def test_the_oracle_is_the_one_condition_that_reads_true_poses():
    station = build_station(_scenario(MUG), planner="collaborative", condition="oracle")
    readers = {consumer for consumer, producer, port in _upstream(station.diagram, station.ik_filter)
               if producer == "plant" and port == "body_poses"}
    assert readers == {"head_camera_pose", "recognizer"}


def test_the_planning_scene_holds_only_perceived_geometry():
    """In the novel condition no detection outweighs the cluster: the obstacles are the estimated table slab and
    the cluster's solid (its points and their foot on the table), no model mesh."""
    station = build_station(_scenario(MUG), planner="collaborative", condition="novel")
    _, context = observe(station)
    world = station.world_model.world_model_output_port.Eval(station.world_model.GetMyContextFromRoot(context))
    segmentation = station.segmentation(context)
    (obj,) = world.objects
    assert obj.detection is None and len(obj.model_points) == 0
    np.testing.assert_array_equal(obj.points, segmentation.clusters[0].points)
    np.testing.assert_array_equal(obj.solid[: len(obj.points)], obj.points)
    scene = PlanningScene.from_world_model(world, station.scenario.torso_height)
    inspector = scene.scene_graph.model_inspector()
    from pydrake.geometry import Role

    names = {inspector.GetName(g) for g in inspector.GetAllGeometryIds(Role.kProximity)}
    not_robot = {n for n in names if not n.startswith("pr2")}
    assert not_robot == {"perceived_table", "perceived_object_0"}, not_robot
    # The rest of the solid is the cluster's foot on the estimated table, nothing from the mug's mesh.
    foot = obj.solid[len(obj.points):]
    np.testing.assert_allclose(segmentation.table.height_above(foot), 0.0, atol=1e-9)
    np.testing.assert_allclose(foot[:, :2], obj.points[:, :2], atol=1e-3)
    # With a trusted detection, the model's hull is placed at the *fitted* pose (not the true one).
    detections = station.detections(context)
    trusted = estimate_world(segmentation, detections, trust="top")
    det = trusted.objects[0].detection
    assert det is not None and det.model == detections[0].detections[0].model != "mug_tall"


@pytest.mark.slow  # two objects picked and dropped: about 25 s of simulated time
def test_a_table_of_two_objects_is_cleared(tmp_path):
    scenario = _scenario(ObjectPlacement(model="can_soup", x=0.62, y=-0.18, yaw=0.3),
                         ObjectPlacement(model="bottle_water", x=0.62, y=0.08))
    station = build_station(scenario, planner="collaborative")
    assert station.executive.max_attempts == 4  # one per object, plus two
    report = run_report(run_station(station))
    assert report.success, report.reason
    assert report.stopped == "table clear" and report.n_cleared == 2 and report.left == []
    assert sorted(a.object for a in report.attempts) == ["bottle_water", "can_soup"]
    assert all(a.success and a.cleared for a in report.attempts)
    # Each attempt picked the most confident feasible grasp of that look, and the objects are on the floor.
    assert all(o["final_pose"]["z"] < 0.2 and not o["on_table"] for o in report.objects)
    assert report.attempts[1].look_time > report.attempts[0].look_time + 5.0


def test_an_object_wider_than_the_gripper_is_left_with_its_reason():
    report = run_report(run_station(build_station(_scenario(ObjectPlacement(model="box_large", x=0.66, y=-0.08)),
                                                  planner="cluster", clear_table=True)))
    assert not report.success and report.attempts == [] and report.stopped == "no feasible grasp"
    (left,) = report.left
    assert left["object"] == "box_large" and "wider than the gripper opening" in left["reason"]


def test_the_builder_checks_its_options():
    with pytest.raises(ValueError, match="planner"):
        build_station(_scenario(MUG), planner="telepathic")
    with pytest.raises(ValueError, match="condition"):
        build_station(_scenario(MUG), condition="psychic")
    with pytest.raises(ValueError, match="grasps"):
        build_station(_scenario(MUG), planner="given")
    with pytest.raises(ValueError, match="oracle"):
        build_station(_scenario(ObjectPlacement(mesh="my.stl")), condition="oracle")


def test_the_diagram_is_documented_by_its_graphviz():
    station = build_station(_scenario(MUG), planner="collaborative")
    dot = station.graphviz()
    for name in ("head_camera", "stereo_noise", "depth_to_cloud", "segmenter", "recognizer", "cluster_planner",
                 "database_planner", "collaborative_planner", "world_model", "ik_filter", "grasp_executive",
                 "outcome_monitor", "plant", "scene_graph"):
        assert name in dot, name
    ports = {p for s in station.diagram.GetSystems() for p in
             [s.get_input_port(i).get_name() for i in range(s.num_input_ports())]}
    assert {"segmentation", "detections", "cluster_plan", "representations", "world_model", "choice"} <= ports


@pytest.mark.slow  # one PR2 execution, recorded
def test_meshcat_shows_what_the_robot_saw_and_planned_at_each_look():
    from pydrake.geometry import Meshcat

    meshcat = Meshcat()
    station = build_station(_scenario(ObjectPlacement(model="can_soup", x=0.65, y=-0.05)), planner="cluster",
                            meshcat=meshcat)
    report = run_report(run_station(station, record=True))
    assert report.success, report.reason
    for path in ("looks/0/clusters/0", "looks/0/grasps/000/palm", "looks/0/chosen", "visualizer/pr2",
                 "visualizer/table_visual"):
        assert meshcat.HasPath(f"/drake/{path}"), path
    assert not meshcat.HasPath("/drake/looks/1")  # one look: the table was not cleared, the run is one attempt
    assert len(meshcat.StaticHtml()) > 1_000_000
