"""Resumption and checkpoint bookkeeping shared by the training loops.

A :class:`TrainingRun` starts from a fresh state or, with ``resume_from``, from a
checkpoint of the same model whose network configuration equals the requested one; it
keeps the run history (one entry per invocation: command, steps, wall time) and the
validation log, and writes both into the checkpoint's JSON sidecar with every checkpoint.
A loop returns a :class:`TrainResult`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

from dtvsfm_jax.checkpoints.store import load_checkpoint, load_metadata, save_checkpoint
from dtvsfm_jax.errors import InputError


class TrainResult(NamedTuple):
    """What a training loop returns: final state, the validation log and the sidecar metadata written last."""

    state: dict
    validation: list
    metadata: dict


class TrainingRun:
    """One invocation of a trainer: its starting state, history and checkpoint writer.

    Args:
      model: the model name recorded in the sidecar (``"flow"``, ``"depth"``).
      network_config_class: the network config dataclass (with ``from_dict``).
      config: the training config (with ``network`` and ``steps``).
      checkpoint_path: where :meth:`write` saves.
      command: the command line recorded in the sidecar.
      state: the freshly initialised train state (its structure is the load target).
      resume_from: a checkpoint to continue from, or None.
    """

    def __init__(self, model: str, network_config_class, config, checkpoint_path, command: str, state,
                 resume_from=None):
        self.started = time.perf_counter()
        self.model, self.config, self.checkpoint_path, self.command = model, config, checkpoint_path, command
        self.history, self.validation = [], []
        if resume_from is not None:
            metadata = load_metadata(resume_from)
            if metadata.get("model") != model:
                raise InputError(f"{resume_from}: not a {model} checkpoint (model {metadata.get('model')!r})")
            if network_config_class.from_dict(metadata["config"]["network"]) != config.network:
                raise InputError(f"{resume_from}: its network configuration differs from the requested one")
            state = load_checkpoint(resume_from, state)
            self.history, self.validation = list(metadata["history"]), list(metadata["validation"])
        self.state = state
        self.start_step = int(state["step"])
        if self.start_step > config.steps:
            raise InputError(f"checkpoint is at step {self.start_step}, beyond the requested {config.steps} steps")

    def write(self, state, step: int) -> dict:
        """Save ``state`` at ``step`` with the sidecar; returns the sidecar's metadata."""
        run = {"command": self.command, "start_step": self.start_step, "end_step": step,
               "wall_time_s": round(time.perf_counter() - self.started, 1)}
        metadata = {"model": self.model, "step": step, "config": dataclasses.asdict(self.config),
                    "command": self.command, "history": self.history + [run], "validation": self.validation,
                    "train_wall_time_s": round(sum(r["wall_time_s"] for r in self.history + [run]), 1)}
        save_checkpoint(self.checkpoint_path, state, metadata)
        return metadata
