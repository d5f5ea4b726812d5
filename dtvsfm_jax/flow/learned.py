"""The learned flow backend: the Flax network of :mod:`dtvsfm_jax.flow.network` with trained weights.

``LearnedFlow()`` loads the checkpoint shipped with the package,
``dtvsfm_jax/checkpoints/flow_small.msgpack`` (trained by ``dtvsfm train flow``; its
JSON sidecar records the network configuration, the command and the training time);
``LearnedFlow(checkpoint=PATH)`` loads another one written by the same command.

A call runs the network once on the batched pair ``(r, s), (s, r)`` at the input
resolution and returns the mean flow of each direction with its confidence
``P(|y - mu|_inf < R)`` (:mod:`dtvsfm_jax.flow.mixture`; ``R`` from the checkpoint's
configuration). The network was trained on small synthetic images; far larger images
or motions than it has seen are outside what it has learned.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.checkpoints.shipped import shipped_checkpoint
from dtvsfm_jax.checkpoints.store import load_checkpoint, load_metadata
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.flow.base import FlowPrediction
from dtvsfm_jax.flow.network import FlowNetConfig, FlowNetwork, predict_flow_and_confidence
from dtvsfm_jax.validation import check_image_pair

#: The checkpoint shipped with the package (it may be missing in a source tree).
DEFAULT_CHECKPOINT = shipped_checkpoint("flow_small")


class LearnedFlow:
    """Flow backend running the trained network; see the module docstring."""

    def __init__(self, checkpoint: str | os.PathLike | None = None):
        path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        if not path.is_file():
            raise InputError(f"{path}: flow checkpoint not found (write one with `dtvsfm train flow --out {path}`)")
        metadata = load_metadata(path)
        if metadata.get("model") != "flow":
            raise InputError(f"{path}: not a flow checkpoint (model {metadata.get('model')!r})")
        self.checkpoint = path
        self.config = FlowNetConfig.from_dict(metadata["config"]["network"])
        image = jax.ShapeDtypeStruct((1, 2 * self.config.stride, 2 * self.config.stride, 3), jnp.float32)
        template = jax.eval_shape(FlowNetwork(self.config).init, jax.random.PRNGKey(0), image, image)
        self.params = load_checkpoint(path, {"params": template})["params"]
        self._predict = jax.jit(lambda params, a, b: predict_flow_and_confidence(self.config, params, a, b))

    def __call__(self, image_r: np.ndarray, image_s: np.ndarray) -> FlowPrediction:
        """Flow and confidence both ways for ``(H, W, 3)`` float32 RGB images in ``[0, 1]``."""
        image_r, image_s = check_image_pair(image_r, image_s)
        flow, conf = self._predict(self.params, jnp.asarray(image_r)[None], jnp.asarray(image_s)[None])
        flow, conf = np.asarray(flow, np.float32), np.asarray(conf, np.float32)
        finite = np.all(np.isfinite(flow), axis=-1)
        flow = np.where(finite[..., None], flow, 0.0)
        conf = np.where(finite, np.clip(conf, 0.0, 1.0), 0.0)
        return FlowPrediction(flow_r2s=flow[0], flow_s2r=flow[1], confidence_r=conf[0], confidence_s=conf[1])
