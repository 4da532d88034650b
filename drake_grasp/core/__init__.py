"""Collaborative grasp-planning core: plain numpy functions, no simulator needed.

Implements the algorithmic heart of Brook, Ciocarlie and Hsiao (ICRA 2011):

* :class:`GraspSet` -- grasps (grasp-frame poses, widths, confidences, proposing
  representation) as validated, read-only columns; "no grasp" is an empty set.
* :func:`similarity` -- the grasp kernel N(g, h) (Gaussian in position, Dimroth-Watson in
  orientation, invariant to the jaw's half turn about its approach axis).
* :func:`regress` / :class:`GraspRegressor` -- data-driven confidence regression over known
  grasps (Eq. 2-3), truncated k-d tree path and exact dense path, with exact handling of
  rotationally symmetric models.
* :func:`perturb`, :func:`robust`, :func:`robust_evaluate` -- execution-error robustness
  (Eq. 4).
* :func:`representation_weights`, :func:`combine`, :func:`naive_select` -- representation
  confidences (Eq. 5-6), consensus ranking with post-processing (Eq. 1), the naive baseline.

Conventions (docs/core.md): metres and radians; poses are (N, 4, 4) homogeneous transforms
X_AG of the grasp frame G (+x approach, +y closing direction); a symmetric model's axis is given
in the model frame and passes through its origin.
"""

from .combiner import (
    CombinedGrasps,
    combine,
    in_model_frame,
    merge_near_duplicates,
    naive_select,
    representation_weights,
)
from .grasp_set import GraspSet, concatenate
from .perturbation import PERTURBATION_WEIGHTS, perturb, robust, robust_evaluate
from .regression import GraspRegressor, regress
from .similarity import orientation_overlap, similarity

__all__ = [
    "GraspSet",
    "concatenate",
    "similarity",
    "orientation_overlap",
    "regress",
    "GraspRegressor",
    "perturb",
    "robust",
    "robust_evaluate",
    "PERTURBATION_WEIGHTS",
    "representation_weights",
    "combine",
    "CombinedGrasps",
    "merge_near_duplicates",
    "naive_select",
    "in_model_frame",
]
