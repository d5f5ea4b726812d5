"""Batched, multi-device pose estimation: :func:`estimate_poses`.

The post-flow pipeline of one pair with the JAX RANSAC backend
(:func:`.post_flow.estimate_pose_from_flow`, without sparse matches and with the WBA
depth in the refinement rounds) is vmapped over the batch axis and jit-compiled once. The batch is laid out over a
one-dimensional device :class:`jax.sharding.Mesh` named ``"batch"``: each device receives
its contiguous share of the pairs, runs the compiled vmapped pipeline on it (the calls are
dispatched asynchronously, so the devices work concurrently), and the per-device results
are assembled into global arrays with ``NamedSharding(mesh, PartitionSpec("batch"))``
(:func:`jax.make_array_from_single_device_arrays`). The pairs are independent, so no
device ever waits for another. A compiled program belongs to one device, so the first call
compiles the pipeline once per device.

CPU devices run their shares one after another: every CPU device, simulated ones included,
computes on the same host cores, and concurrent executions on simulated devices can
dead-lock (the second call on a mesh of two or of four simulated devices on a two-core
machine hung at zero CPU load). On accelerators the shares run concurrently.

Why not one SPMD program over the mesh: letting the partitioner split the vmapped
pipeline inserts all-gathers (around ``lax.top_k`` of the grid sample and of the RANSAC),
and on the CPU backend with simulated devices (``--xla_force_host_platform_device_count``)
such programs were seen to dead-lock; a ``shard_map`` of the same function did too.
Per-device dispatch has neither problem and runs unchanged on one CPU, on several local
accelerators, and on several hosts.

Multi-host use: call ``jax.distributed.initialize()`` on every host before anything else
(on managed clusters it finds the coordinator itself; otherwise pass
``coordinator_address``, ``num_processes`` and ``process_id``), then build the mesh over
``jax.devices()`` (all hosts' devices, the default here) and give every host the same
global batch: each host computes the shares of its own (addressable) devices, and the
result is one global array spanning all hosts. The batch size is padded up to a multiple
of the device count by repeating the last pair; the padding is dropped from the result
(which is then gathered on the first device; on several hosts the batch must be a
multiple of the device count).

Keys: pair ``b`` uses ``jax.random.fold_in(key, b)``; the per-pair pipeline with the
JAX backend uses ``fold_in(key(seed), 0)``, so a batch of one reproduces it (for a flow
backend without sparse matches, or with ``use_sparse_matches`` off).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dtvsfm_jax.buckets import round_up
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pipeline.config import JAX_RANSAC, PipelineConfig
from dtvsfm_jax.pipeline.initial_pose import DenseFlow, padded_sparse_matches
from dtvsfm_jax.pipeline.post_flow import PoseEstimate, estimate_pose_from_flow
from dtvsfm_jax.pose.ransac import RansacConfig
from solvers.compilation import jit as solver_jit


def batch_mesh(devices=None) -> Mesh:
    """A one-axis mesh named ``"batch"`` over ``devices`` (default: every device)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("batch",))


def pair_keys(key: jnp.ndarray, batch: int) -> jnp.ndarray:
    """The per-pair keys ``fold_in(key, b)`` for ``b < batch``."""
    return jax.vmap(lambda b: jax.random.fold_in(key, b))(jnp.arange(batch))


@partial(solver_jit, static_argnames="config")
def _estimate_batch(flows_r2s, flows_s2r, confidences_r, confidences_s, K_r, K_s, keys, config):
    """The vmapped per-pair pipeline on one device's share of the batch."""
    no_sparse = padded_sparse_matches(None)

    def one_pair(flow_r2s, flow_s2r, confidence_r, confidence_s, K_r, K_s, key):
        return estimate_pose_from_flow(DenseFlow(flow_r2s, flow_s2r, confidence_r, confidence_s), K_r, K_s,
                                       no_sparse, key, config=config)

    return jax.vmap(one_pair)(flows_r2s, flows_s2r, confidences_r, confidences_s, K_r, K_s, keys)


#: The batched path's default configuration: the JAX RANSAC backend.
BATCHED_CONFIG = PipelineConfig(ransac=JAX_RANSAC)


def estimate_poses(flows_r2s, flows_s2r, confidences_r, confidences_s, K_r, K_s, key=None,
                   config: PipelineConfig = BATCHED_CONFIG, mesh: Mesh | None = None) -> PoseEstimate:
    """Pose and depth of a batch of pairs, spread over the devices of ``mesh``.

    Args:
      flows_r2s, flows_s2r: ``(B, H, W, 2)`` flows of equal-size pairs.
      confidences_r, confidences_s: ``(B, H, W)`` in ``[0, 1]``.
      K_r, K_s: ``(B, 3, 3)`` intrinsics (or ``(3, 3)``, shared by the batch).
      key: a JAX key; default ``jax.random.key(config.seed)``.
      config: the pipeline configuration (static); its ``ransac`` must be a
        :class:`~dtvsfm_jax.pose.ransac.RansacConfig` and its refinement depth "wba" (the
        batch brings no images for the depth network).
      mesh: a one-axis mesh named ``"batch"``; default :func:`batch_mesh` over all devices.

    Returns:
      :class:`~dtvsfm_jax.pipeline.post_flow.PoseEstimate` with a leading batch axis,
      sharded over ``mesh`` (gathered on one device when the batch had to be padded).
    """
    if not isinstance(config.ransac, RansacConfig):
        raise InputError("the batched path runs the JAX RANSAC: config.ransac must be a RansacConfig "
                         "(e.g. dtvsfm_jax.pipeline.config.JAX_RANSAC)")
    if config.refinement.depth != "wba":
        raise InputError("the batched path has no images for the depth network: refinement depth must be 'wba'")
    flows_r2s = np.asarray(flows_r2s, np.float32)
    if flows_r2s.ndim != 4 or flows_r2s.shape[-1] != 2:
        raise InputError(f"flows_r2s must be (B, H, W, 2), got {flows_r2s.shape}")
    batch = flows_r2s.shape[0]
    expected = {"flows_s2r": flows_r2s.shape, "confidences_r": flows_r2s.shape[:3],
                "confidences_s": flows_r2s.shape[:3]}
    for name, value in (("flows_s2r", flows_s2r), ("confidences_r", confidences_r), ("confidences_s", confidences_s)):
        if np.shape(value) != expected[name]:
            raise InputError(f"{name} must have shape {expected[name]}, got {np.shape(value)}")
    key = jax.random.key(config.seed) if key is None else key
    inputs = [flows_r2s, np.asarray(flows_s2r, np.float32), np.asarray(confidences_r, np.float32),
              np.asarray(confidences_s, np.float32),
              np.broadcast_to(np.asarray(K_r, np.float32), (batch, 3, 3)),
              np.broadcast_to(np.asarray(K_s, np.float32), (batch, 3, 3)),
              jax.random.key_data(pair_keys(key, batch))]
    mesh = batch_mesh() if mesh is None else mesh
    devices = list(mesh.devices.flat)
    padded = round_up(batch, len(devices))
    if padded != batch and jax.process_count() > 1:
        raise InputError(f"on several hosts the batch ({batch}) must be a multiple of the device count "
                         f"({len(devices)})")
    if padded != batch:
        inputs = [np.concatenate([x, np.repeat(x[-1:], padded - batch, axis=0)]) for x in inputs]
    share = padded // len(devices)
    shares = {}
    for index, device in enumerate(devices):
        if device.process_index != jax.process_index():
            continue
        chunk = [jax.device_put(x[index * share:(index + 1) * share], device) for x in inputs]
        chunk[-1] = jax.random.wrap_key_data(chunk[-1])
        shares[device] = _estimate_batch(*chunk, config=config)  # asynchronous dispatch
        if device.platform == "cpu":
            jax.block_until_ready(shares[device])  # one share at a time on the host's cores (module docstring)
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    local = list(shares.values())

    def assemble(*parts):
        return jax.make_array_from_single_device_arrays((padded,) + parts[0].shape[1:], sharding, list(parts))

    if padded == batch:
        return jax.tree_util.tree_map(assemble, *local)
    return jax.tree_util.tree_map(
        lambda *parts: jnp.concatenate([jax.device_put(p, devices[0]) for p in parts])[:batch], *local)
