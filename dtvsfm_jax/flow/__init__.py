"""Dense flow with confidence: the interface (:mod:`.base`) and its backends.

``make_flow_backend("classical")`` needs no weights (OpenCV matching and DIS);
``make_flow_backend("learned")`` is the Flax network. Backends are imported lazily.
"""

from dtvsfm_jax.flow.base import (
    FLOW_BACKENDS,
    FlowBackend,
    FlowPrediction,
    SparseCorrespondences,
    make_flow_backend,
)

__all__ = [
    "FLOW_BACKENDS",
    "FlowBackend",
    "FlowPrediction",
    "SparseCorrespondences",
    "make_flow_backend",
]
