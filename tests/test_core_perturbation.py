"""Execution-error perturbations (Eq. 4)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drake_grasp.core import PERTURBATION_WEIGHTS, GraspSet, perturb, robust, robust_evaluate


def poses(n, seed=0):
    rng = np.random.default_rng(seed)
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    X[:, :3, 3] = rng.uniform(-0.1, 0.1, (n, 3))
    return X


def test_seven_poses_offset_along_the_grasps_own_axes():
    X = poses(4)
    P, w = perturb(X, d=0.01)
    assert P.shape == (4, 7, 4, 4) and w.shape == (7,)
    R = X[:, :3, :3]
    for n in range(4):
        np.testing.assert_array_equal(P[n, 0], X[n])  # the centre is the grasp itself
        for k, (axis, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)]):
            off = P[n, k + 1, :3, 3] - X[n, :3, 3]
            np.testing.assert_allclose(off, sign * 0.01 * R[n, :, axis], atol=1e-15)
            np.testing.assert_array_equal(P[n, k + 1, :3, :3], R[n])  # orientation unchanged
            np.testing.assert_array_equal(P[n, k + 1, 3], [0, 0, 0, 1])


def test_weights():
    _, w = perturb(np.eye(4))
    np.testing.assert_allclose(w, [3 / 9] + [1 / 9] * 6)
    assert w.sum() == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(PERTURBATION_WEIGHTS, w)
    # The unscented-transform reading: per-axis variance 2 d^2 / 9 -> sigma = 0.47 cm at 1 cm.
    assert np.sqrt(2 * 0.01 ** 2 / 9) == pytest.approx(0.0047, abs=1e-4)


def test_robust_of_a_constant_is_the_constant():
    X = poses(5)
    f = robust(lambda Y: np.full(len(Y), 0.37))
    np.testing.assert_allclose(f(X), 0.37, atol=1e-15)


def test_robust_of_an_affine_function_of_position_is_its_centre_value():
    # Symmetric offsets cancel: sum_p w_p (a . p_p + b) = a . p + b.
    a, b = np.array([0.3, -1.2, 2.0]), 0.1
    X = poses(6)
    out = robust_evaluate(lambda Y: Y[:, :3, 3] @ a + b, X, d=0.02)
    np.testing.assert_allclose(out, X[:, :3, 3] @ a + b, atol=1e-12)


def test_robust_averages_the_perturbed_values():
    # An evaluator that is 1 only at the +x perturbation of a grasp at the origin: 1/9.
    X = np.eye(4)
    f = lambda Y: np.isclose(Y[:, 0, 3], 0.01).astype(float)  # noqa: E731
    assert robust_evaluate(f, X)[0] == pytest.approx(1 / 9)


def test_one_batched_call():
    calls = []

    def evaluator(Y):
        calls.append(Y.shape)
        return np.zeros(len(Y))

    robust(evaluator)(GraspSet(poses(8), 0.05))
    assert calls == [(56, 4, 4)]
    assert robust_evaluate(evaluator, np.zeros((0, 4, 4))).shape == (0,)


def test_validation():
    with pytest.raises(ValueError):
        perturb(np.eye(4), d=-0.01)
    with pytest.raises(ValueError, match="shape"):
        robust_evaluate(lambda Y: np.zeros(3), poses(2))
