"""Stereo depth-noise model: what a PR2 narrow-stereo pair does to a perfect depth image.

Two effects dominate real stereo clouds (the PR2's published geometry):

* depth noise that grows with the square of depth, because a constant disparity error maps to a
  depth error ``sigma_z = z**2 * sigma_disparity / (f * b)``;
* missing pixels near depth discontinuities, where the two views see different surfaces and
  block matching fails, plus scattered dropouts on untextured or specular patches.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F
from scipy import ndimage

from drake_grasp.scenario import CameraConfig

#: Value written into dropped pixels: Drake's "too far" marker, which DepthImageToPointCloud
#: turns into a non-finite point.
DROPPED = np.float32(np.inf)


def depth_edge_mask(depth: np.ndarray, jump: float, dilate_px: int) -> np.ndarray:
    """Pixels within ``dilate_px`` of a depth discontinuity larger than ``jump``.

    Parameters
    ----------
    depth : (H, W) float array; non-finite or non-positive values are invalid pixels.
    jump : depth difference (m) between 4-neighbours that counts as a discontinuity.
    dilate_px : how far (pixels) the dropout spreads from the discontinuity.

    Returns
    -------
    (H, W) bool array.
    """
    valid = np.isfinite(depth) & (depth > 0)
    z = np.where(valid, depth, 0.0)
    edge = np.zeros(depth.shape, bool)
    # A pixel is on an edge if a neighbour is much nearer or farther, or is invalid (the border
    # between an object and missing background is a discontinuity too).
    for axis in (0, 1):
        dz = np.abs(np.diff(z, axis=axis)) > jump
        dz |= np.diff(valid.astype(np.int8), axis=axis) != 0
        if axis == 0:
            edge[1:, :] |= dz
            edge[:-1, :] |= dz
        else:
            edge[:, 1:] |= dz
            edge[:, :-1] |= dz
    if dilate_px > 1:
        edge = ndimage.binary_dilation(edge, iterations=dilate_px - 1)
    return edge & valid


def apply_stereo_noise(
    depth: np.ndarray,
    config: CameraConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Return a noisy copy of a depth image, with dropped pixels set to :data:`DROPPED`.

    Parameters
    ----------
    depth : (H, W) or (H, W, 1) float array of depths along the optical axis (m).
    config : camera intrinsics and noise parameters.
    rng : source of randomness; the same generator state gives the same output.

    Returns
    -------
    float32 array of the input's shape.
    """
    shape = depth.shape
    z = np.asarray(depth, np.float64).reshape(shape[0], shape[1])
    valid = np.isfinite(z) & (z > 0)
    sigma = z**2 * config.disparity_noise_px / (config.focal_length_px * config.baseline)
    noise = rng.standard_normal(z.shape)
    out = np.where(valid, z + np.where(valid, sigma, 0.0) * noise, z)
    drop = depth_edge_mask(z, config.edge_jump, config.edge_dropout_px)
    if config.random_dropout > 0:
        drop |= rng.random(z.shape) < config.random_dropout
    out[drop & valid] = DROPPED
    return out.astype(np.float32).reshape(shape)


class StereoNoise(LeafSystem):
    """Adds stereo depth noise and dropouts to a depth image.

    .. pydrake_system::

        name: StereoNoise
        input_ports:
        - depth_image
        output_ports:
        - noisy_depth_image

    The noise is a pure function of ``seed`` and the context time, so evaluating the same context
    twice, or rebuilding the diagram with the same seed, gives the same image.
    """

    def __init__(self, config: CameraConfig, seed: int = 0):
        super().__init__()
        self._config = config
        self._seed = int(seed)
        model = AbstractValue.Make(ImageDepth32F(config.width, config.height))
        self.depth_image_input_port = self.DeclareAbstractInputPort("depth_image", model)
        self.noisy_depth_image_output_port = self.DeclareAbstractOutputPort(
            "noisy_depth_image",
            lambda: AbstractValue.Make(ImageDepth32F(config.width, config.height)),
            self._calc_noisy_depth,
        )

    def _calc_noisy_depth(self, context, output):
        image = self.depth_image_input_port.Eval(context)
        tick = int(round(context.get_time() * 1e6))
        rng = np.random.default_rng([self._seed, tick])
        noisy = apply_stereo_noise(np.asarray(image.data), self._config, rng)
        result = output.get_mutable_value()
        result.resize(image.width(), image.height())
        result.mutable_data[:] = noisy
