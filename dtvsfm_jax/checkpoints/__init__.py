"""Checkpoints: the ones shipped with the package and the file format of every checkpoint.

This folder holds the shipped checkpoints (``flow_small``, ``depth_small``: a
``.msgpack`` of arrays and its ``.json`` sidecar each, package data);
:mod:`.shipped` gives their paths by name and :mod:`.store` saves and loads any
checkpoint. Both networks (inference) and the training loops import from here, so
inference never imports training.
"""
