"""The stages of the paper wired together (its Fig. 2), and their one configuration tree.

``TwoViewSfM(PipelineConfig()).run(image_r, image_s, K_r, K_s)`` returns a
:class:`TwoViewResult`. Every stage is a plain function in its own module and can be
called and tested alone: :mod:`.correspondences` (the grid sample and the mask),
:mod:`.initial_pose` (the host and the JAX RANSAC backends), :mod:`.post_flow` (the one
path after the initial pose: mask, WBA, refinement), :mod:`.bundle_refinement` (the WBA
from two depth starts and the refinement rounds), :mod:`.refinement` (induced-flow
re-weighting), :mod:`.refinement_depth` (the rounds' depth), :mod:`.result` (the result,
built in one place), :mod:`.two_view` (the composition), :mod:`.batched` (many pairs on
many devices), :mod:`.config` (the configuration).

Importing the package, or its configuration, loads neither OpenCV nor a flow backend nor
a network: :class:`TwoViewSfM`, which imports every stage, is loaded on first use.
"""

import importlib

from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.pipeline.result import TwoViewResult

__all__ = ["PipelineConfig", "TwoViewResult", "TwoViewSfM"]


def __getattr__(name: str):
    if name == "TwoViewSfM":
        return importlib.import_module("dtvsfm_jax.pipeline.two_view").TwoViewSfM
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
