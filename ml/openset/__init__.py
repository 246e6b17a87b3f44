"""Open-set detection (paper Sect. 6): the intraspread-objectosphere loss and its metrics.

* :mod:`ml.openset.losses`: entropic open-set, objectosphere and intraspread terms (pure tensors).
* :mod:`ml.openset.heads`: :class:`~ml.openset.heads.OpenSetRoIHeads` (torchvision's RoI heads
  with the classifier loss replaced; box regression unchanged) and
  :func:`~ml.openset.heads.build_open_set_detector`.
* :mod:`ml.openset.metrics`: A-OSE, Wilderness Impact, unknown false positives by score.
* :mod:`ml.openset.rejection`: feature-magnitude rejection with a threshold fitted on training data.
* :mod:`ml.openset.tsne`: t-SNE of RoI features (Fig. 5 of the paper).
* :mod:`ml.openset.data`: the experiment's datasets (simulated cell, ETH-80).

Submodules are imported explicitly (nothing here), so that :mod:`ml.evaluation` can use the
metrics without pulling in the detector.
"""
