"""The explicit grasp-quality metric (drake_grasp.planning.grasp_quality)."""

import numpy as np
import pytest
import trimesh

from drake_grasp.planning import grasp_quality as gq
from drake_grasp.core import PERTURBATION_WEIGHTS, perturb

RADIUS, HEIGHT = 0.03, 0.12


@pytest.fixture(scope="module")
def cylinder():
    mesh = trimesh.creation.cylinder(radius=RADIUS, height=HEIGHT, sections=64)
    mesh.apply_translation([0.0, 0.0, HEIGHT / 2])  # standing on the table z_O = 0
    return gq.GraspQualityEvaluator(mesh, friction=0.5)


def side_grasp(z=0.06, along=0.0, across=0.0, azimuth=0.0):
    """A horizontal side grasp approaching the cylinder axis, offset along its approach and closing axes."""
    a = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
    X = np.eye(4)
    X[:3, 0] = a
    X[:3, 2] = [0.0, 0.0, 1.0]
    X[:3, 1] = np.cross(X[:3, 2], a)
    X[:3, 3] = np.array([0.0, 0.0, z]) + along * a + across * X[:3, 1]
    return X


def top_grasp(z):
    X = np.eye(4)
    X[:3, 0] = [0.0, 0.0, -1.0]
    X[:3, 1] = [0.0, 1.0, 0.0]
    X[:3, 2] = np.cross(X[:3, 0], X[:3, 1])
    X[:3, 3] = [0.0, 0.0, z]
    return X


def test_centred_antipodal_grasp_beats_off_centre_ones(cylinder):
    X = np.array([side_grasp(), side_grasp(along=-0.02), side_grasp(across=0.012)])
    q, d = cylinder.evaluate(X, 0.08, return_details=True)
    assert d["reason"].tolist() == [gq.OK] * 3
    assert q[0] > 0
    assert q[0] > q[1] and q[0] > q[2]
    # The contacts are on the diameter: the fingers close on the full width.
    assert d["span"][0] == pytest.approx(2 * RADIUS, abs=5e-4)
    assert d["offset"][2] == pytest.approx(0.012, abs=5e-4)


def test_misses_and_collisions_score_zero(cylinder):
    X = np.array([
        side_grasp(along=-0.2),  # far in front of the object: the fingers close on nothing
        side_grasp(along=0.02),  # too deep: the palm hits the cylinder
        side_grasp(z=0.004),  # the fingers go through the table
        top_grasp(HEIGHT - 0.06),  # from above, too deep: the palm lands on the top face
        side_grasp(across=0.045),  # a finger lands on the object
    ])
    q, d = cylinder.evaluate(X, 0.08, return_details=True)
    assert q.tolist() == [0.0] * 5
    assert d["reason"].tolist() == [gq.MISS, gq.COLLISION, gq.TABLE, gq.COLLISION, gq.COLLISION]


def test_too_wide_object_collides(cylinder):
    # Opening narrower than the cylinder: the fingers start inside it.
    q, d = cylinder.evaluate(side_grasp()[None], 0.03, return_details=True)
    assert q[0] == 0 and d["reason"][0] == gq.COLLISION


def test_top_grasp_on_a_short_cylinder_works():
    mesh = trimesh.creation.cylinder(radius=0.03, height=0.05, sections=64)
    mesh.apply_translation([0.0, 0.0, 0.025])
    ev = gq.GraspQualityEvaluator(mesh)
    q = ev.evaluate(top_grasp(0.03)[None], 0.08)
    assert q[0] > 0


def test_vectorised_matches_one_at_a_time(cylinder):
    rng = np.random.default_rng(0)
    X = np.repeat(side_grasp()[None], 12, axis=0)
    X[:, :3, 3] += rng.normal(0, 0.006, (12, 3))
    w = rng.uniform(0.065, 0.08, 12)
    batch = cylinder.evaluate(X, w)
    single = np.array([cylinder.evaluate(X[i:i + 1], w[i:i + 1])[0] for i in range(12)])
    np.testing.assert_allclose(batch, single, rtol=0, atol=1e-12)
    assert (batch > 0).sum() >= 6


def test_robust_is_the_eq4_weighted_mean(cylinder):
    X = np.array([side_grasp(), side_grasp(along=-0.015)])
    poses, w = perturb(X)
    manual = cylinder.evaluate(poses.reshape(-1, 4, 4), np.repeat([0.08, 0.08], 7)).reshape(2, 7) @ w
    np.testing.assert_allclose(cylinder.robust(X, [0.08, 0.08]), manual)
    np.testing.assert_allclose(PERTURBATION_WEIGHTS.sum(), 1.0)
    # The evaluator protocol (poses only) works with core's robust wrapper.
    assert cylinder(X).shape == (2,)


def test_ferrari_canny_of_a_symmetric_set():
    # The 12 unit wrenches +-e_i: the hull is the 6-D cross-polytope, whose inradius is 1/sqrt(6).
    W = np.vstack([np.eye(6), -np.eye(6)])
    assert gq.ferrari_canny(W) == pytest.approx(1 / np.sqrt(6), rel=1e-6)
    assert gq.ferrari_canny(np.eye(6)) == 0.0  # origin outside
    assert gq.ferrari_canny(np.zeros((3, 6))) == 0.0  # degenerate


def test_constants_match_the_execution_stack():
    from drake_grasp.execution.ik_filter import IkParams

    assert gq.APPROACH_MARGIN == IkParams().opening_margin
    assert gq.PREGRASP_DISTANCE == IkParams().pregrasp_distance
    assert gq.combined_friction(1.0, 0.5) == pytest.approx(2 / 3)


def test_empty_batch(cylinder):
    assert cylinder.evaluate(np.zeros((0, 4, 4))).shape == (0,)
    assert cylinder.robust(np.zeros((0, 4, 4))).shape == (0,)


def test_rim_pinch_scores_on_the_mesh_and_is_blocked_by_a_convex_hull():
    # A thin-walled tube (open container): pinch its wall from above, one finger inside.
    tube = trimesh.creation.annulus(r_min=0.046, r_max=0.05, height=0.1)
    tube.apply_translation([0.0, 0.0, 0.05])
    X = np.eye(4)
    X[:3, 0] = [0.0, 0.0, -1.0]  # top-down
    X[:3, 1] = [1.0, 0.0, 0.0]  # closing across the wall (radial)
    X[:3, 2] = np.cross(X[:3, 0], X[:3, 1])
    X[:3, 3] = [0.048, 0.0, 0.065]  # pads 1.7-5.3 cm below the rim, the palm just above it
    exact = gq.GraspQualityEvaluator(tube, params=gq.QualityParams(hull_obstacle=False))
    q, d = exact.evaluate(X[None], 0.034, return_details=True)
    assert q[0] > 0 and d["span"][0] == pytest.approx(0.004, abs=1.5e-3)  # a faceted 4 mm wall
    assert not gq.QualityParams().hull_obstacle  # the PR2's gripper links are hydroelastic: the mesh counts
    # Point-contact links would meet the convex hull (how Drake resolves point contact with a mesh).
    hull = gq.GraspQualityEvaluator(tube, params=gq.QualityParams(hull_obstacle=True))
    q, d = hull.evaluate(X[None], 0.034, return_details=True)
    assert q[0] == 0 and d["reason"][0] == gq.COLLISION
