"""Grasp similarity N(g, h): hand-computed values and properties over random poses."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from drake_grasp.core import GraspSet, similarity

settings.register_profile("core", derandomize=True, max_examples=100, deadline=None)
CORE = settings.get_profile("core")


def pose(p=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)):
    X = np.eye(4)
    X[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    X[:3, 3] = p
    return X


def test_one_centimetre_apart():
    # exp(-(0.01)^2 / (2 * 0.01^2)) = exp(-1/2) = 0.60653
    assert similarity(pose(), pose((0.01, 0, 0)))[0, 0] == pytest.approx(0.6065306597, abs=1e-9)


def test_one_centimetre_in_x_and_in_y():
    # |dp|^2 = 2e-4 -> exp(-2e-4 / 2e-4) = exp(-1) = 0.36788
    assert similarity(pose(), pose((0.01, 0.01, 0)))[0, 0] == pytest.approx(0.3678794412,
                                                                              abs=1e-9)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)])
def test_45_degrees_kappa_10(axis):
    # (q_g.q_h)^2 = cos^2(22.5 deg) = 0.8535534; exp(10 * (0.8535534 - 1)) = exp(-1.464466) = 0.2312014
    rv = np.deg2rad(45) * np.asarray(axis, float) / np.linalg.norm(axis)
    assert similarity(pose(), pose(rotvec=rv))[0, 0] == pytest.approx(0.2312014, abs=1e-7)


def test_half_turn_about_approach_axis_is_the_same_grasp():
    assert similarity(pose(), pose(rotvec=(np.pi, 0, 0)))[0, 0] == pytest.approx(1.0, abs=1e-12)
    # ... but a half turn about y or z is not.
    assert similarity(pose(), pose(rotvec=(0, np.pi, 0)))[0, 0] < 1e-4
    # The better of the two: 170 deg about x is 10 deg away from the flipped grasp.
    near_flip = similarity(pose(), pose(rotvec=(np.deg2rad(170), 0, 0)))[0, 0]
    ten = similarity(pose(), pose(rotvec=(np.deg2rad(10), 0, 0)))[0, 0]
    assert near_flip == pytest.approx(ten, abs=1e-12)


def test_bandwidths_and_shapes():
    a = np.stack([pose(), pose((0.02, 0, 0))])
    b = np.stack([pose(), pose((0, 0.01, 0)), pose(rotvec=(0, 0, 0.3))])
    N = similarity(a, b)
    assert N.shape == (2, 3)
    # sigma_p = 2 cm: 1 cm apart -> exp(-1/8)
    assert similarity(pose(), pose((0.01, 0, 0)), sigma_p=0.02)[0, 0] == pytest.approx(
        np.exp(-0.125))
    # kappa = 0 ignores orientation entirely.
    assert similarity(pose(), pose(rotvec=(0, 2.0, 0)), kappa=0.0)[0, 0] == pytest.approx(1.0)
    g = GraspSet(a, 0.05)
    np.testing.assert_allclose(similarity(g, b), N)
    with pytest.raises(ValueError):
        similarity(pose(), pose(), sigma_p=0.0)
    with pytest.raises(ValueError):
        similarity(np.zeros((2, 3, 3)), pose())


# -- properties over random poses -----------------------------------------------------------
coord = st.floats(-0.05, 0.05, allow_nan=False)
quat = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)


@st.composite
def poses(draw):
    X = np.eye(4)
    X[:3, :3] = Rotation.from_quat(draw(quat)).as_matrix()
    X[:3, 3] = [draw(coord), draw(coord), draw(coord)]
    return X


@CORE
@given(poses(), poses())
def test_symmetric_and_bounded(a, b):
    ab = similarity(a, b)[0, 0]
    assert ab == pytest.approx(similarity(b, a)[0, 0], abs=1e-12)
    assert 0.0 <= ab <= 1.0
    assert similarity(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)


@CORE
@given(poses(), poses(), poses())
def test_invariant_to_a_common_rigid_transform(a, b, T):
    T[:3, 3] *= 10  # move far away too
    assert similarity(T @ a, T @ b)[0, 0] == pytest.approx(similarity(a, b)[0, 0], abs=1e-9)


@CORE
@given(poses(), poses())
def test_invariant_to_half_turn_of_either_grasp(a, b):
    flip = pose(rotvec=(np.pi, 0, 0))
    assert similarity(a, b @ flip)[0, 0] == pytest.approx(similarity(a, b)[0, 0], abs=1e-9)
    assert similarity(a @ flip, b)[0, 0] == pytest.approx(similarity(a, b)[0, 0], abs=1e-9)


@CORE
@given(poses(), poses())
def test_matches_the_quaternion_formula(a, b):
    # Reference: the paper's formula with quaternions from scipy, better of h and h*Rx(pi).
    qa = Rotation.from_matrix(a[:3, :3]).as_quat()
    rb = Rotation.from_matrix(b[:3, :3])
    flip = Rotation.from_rotvec([np.pi, 0, 0])
    dot2 = max(np.dot(qa, rb.as_quat()) ** 2, np.dot(qa, (rb * flip).as_quat()) ** 2)
    d2 = np.sum((a[:3, 3] - b[:3, 3]) ** 2)
    ref = np.exp(-d2 / (2 * 0.01 ** 2)) * np.exp(10 * (dot2 - 1))
    assert similarity(a, b)[0, 0] == pytest.approx(ref, rel=1e-9, abs=1e-15)
