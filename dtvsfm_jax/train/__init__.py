"""Training loops of the networks (optax).

:mod:`.flow` and :mod:`.depth` train the flow and depth networks on synthetic scenes
(:mod:`.pair_pool` renders and augments the pairs both use); :mod:`.schedule` and
:mod:`.training_run` hold the optimiser and the resumption shared by every loop. The
checkpoints they write are :mod:`dtvsfm_jax.checkpoints.store`'s.
"""
