"""Stereo noise model: depth-squared noise, dropouts at depth edges, determinism."""

import dataclasses as dc

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.sensors import ImageDepth32F

from drake_grasp.scenario import CameraConfig
from drake_grasp.perception.stereo_noise import StereoNoise, apply_stereo_noise, depth_edge_mask

QUIET = dc.replace(CameraConfig(), random_dropout=0.0, edge_dropout_px=0)


def _noise_std(z, config=QUIET):
    depth = np.full((200, 200), z, np.float32)
    noisy = apply_stereo_noise(depth, config, np.random.default_rng(0))
    return float(np.std(noisy - z))


def test_noise_matches_the_stereo_formula_at_one_metre():
    expected = 1.0**2 * QUIET.disparity_noise_px / (QUIET.focal_length_px * QUIET.baseline)
    assert expected == pytest.approx(0.00288, abs=1e-5)
    assert _noise_std(1.0) == pytest.approx(expected, rel=0.03)


def test_noise_grows_with_depth_squared():
    assert _noise_std(2.0) / _noise_std(1.0) == pytest.approx(4.0, rel=0.05)
    assert _noise_std(0.5) / _noise_std(1.0) == pytest.approx(0.25, rel=0.05)


def test_dropouts_at_depth_edges_only():
    depth = np.full((60, 80), 1.0, np.float32)
    depth[:, 40:] = 1.3  # a 30 cm step between columns 39 and 40
    mask = depth_edge_mask(depth, jump=0.02, dilate_px=2)
    cols = np.flatnonzero(mask.any(axis=0))
    assert set(cols) == {38, 39, 40, 41}
    assert mask[:, 38:42].all()
    config = dc.replace(CameraConfig(), random_dropout=0.0, edge_dropout_px=2)
    noisy = apply_stereo_noise(depth, config, np.random.default_rng(1))
    assert np.isinf(noisy[:, 38:42]).all()
    assert np.isfinite(noisy[:, :38]).all() and np.isfinite(noisy[:, 42:]).all()


def test_small_depth_changes_are_not_edges():
    ramp = np.tile(np.linspace(1.0, 1.05, 100, dtype=np.float32), (50, 1))  # a tilted surface
    assert not depth_edge_mask(ramp, jump=0.02, dilate_px=2).any()


def test_invalid_pixels_stay_invalid_and_border_them_is_dropped():
    depth = np.full((40, 40), 0.9, np.float32)
    depth[10:20, 10:20] = np.inf  # nothing seen (too far)
    noisy = apply_stereo_noise(depth, dc.replace(QUIET, edge_dropout_px=1), np.random.default_rng(2))
    assert np.isinf(noisy[10:20, 10:20]).all()
    assert np.isinf(noisy[9, 12]) and np.isinf(noisy[12, 20])  # the rim of the hole is dropped
    assert np.isfinite(noisy[0, 0])


def test_random_dropout_fraction():
    config = dc.replace(CameraConfig(), random_dropout=0.1, edge_dropout_px=0)
    noisy = apply_stereo_noise(np.full((300, 300), 1.0, np.float32), config, np.random.default_rng(3))
    assert np.mean(~np.isfinite(noisy)) == pytest.approx(0.1, abs=0.01)


def test_same_generator_state_same_output():
    depth = np.tile(np.linspace(0.8, 0.85, 64, dtype=np.float32), (48, 1))
    a = apply_stereo_noise(depth, CameraConfig(), np.random.default_rng(7))
    b = apply_stereo_noise(depth, CameraConfig(), np.random.default_rng(7))
    c = apply_stereo_noise(depth, CameraConfig(), np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert np.isfinite(a).mean() > 0.9
    assert not np.array_equal(a, c)


def _eval_system(seed, t=0.0):
    config = dc.replace(CameraConfig(), width=64, height=48)
    system = StereoNoise(config, seed=seed)
    context = system.CreateDefaultContext()
    context.SetTime(t)
    image = ImageDepth32F(64, 48)
    image.mutable_data[:] = 1.0
    system.depth_image_input_port.FixValue(context, AbstractValue.Make(image))
    return np.array(system.noisy_depth_image_output_port.Eval(context).data)


def test_system_is_a_pure_function_of_seed_and_time():
    np.testing.assert_array_equal(_eval_system(3), _eval_system(3))
    assert not np.array_equal(_eval_system(3), _eval_system(4))
    assert not np.array_equal(_eval_system(3, t=0.0), _eval_system(3, t=0.1))
    assert _eval_system(3).shape == (48, 64, 1)
