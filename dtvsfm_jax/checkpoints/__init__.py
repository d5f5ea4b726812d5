"""Checkpoints: the ones shipped with the package and the file format of every checkpoint.

This folder holds the shipped checkpoints (``flow_small``, ``depth_small``: a
``.msgpack`` of arrays and its ``.json`` sidecar each, package data);
:mod:`.shipped` gives their paths by name and :mod:`.store` saves and loads any
checkpoint; :mod:`.torch_file` reads the state dict of a PyTorch checkpoint without
torch (pretrained weights of other projects), and :mod:`.user_cache` is the folder where
converted weights and compiled programs are kept. Both networks (inference) and the training loops import from here, so
inference never imports training.
"""
