"""Evaluation: one module per step of the paper's protocols (docs/evaluation.md,
docs/internals.md "Evaluation"). Imports go one way, down this list:

- :mod:`~glissando.evaluation.run`: :func:`~glissando.evaluation.run.evaluate`, the
  orchestration of the steps below for ``glissando evaluate``;
- :mod:`~glissando.evaluation.report`, :mod:`~glissando.evaluation.pages`,
  :mod:`~glissando.evaluation.figures`: ``report.md``, ``report.html`` and the figures;
- the protocols: :mod:`~glissando.evaluation.ground_truth_masks` (the paper's),
  :mod:`~glissando.evaluation.detections` (the peers' REAL275 protocol on Mask R-CNN
  detections), :mod:`~glissando.evaluation.pix3d` (Table 4), :mod:`~glissando.evaluation.occlusion`
  (Table 7), and :mod:`~glissando.evaluation.baseline` (the category mean);
- :mod:`~glissando.evaluation.results`: the official results-pickle layout and its NOCS mAP;
- :mod:`~glissando.evaluation.records`: the per-object records and their metrics;
- :mod:`~glissando.evaluation.inference`: running a model over a split (records, no metrics).

The package imports nothing on its own: import the module you need.
"""
