"""The names users import from ``glissando.evaluate``, kept where they were.

Evaluation lives in :mod:`glissando.evaluation`, one module per protocol step (docs/internals.md,
"Evaluation"): :func:`evaluate` is :func:`glissando.evaluation.run.evaluate`;
:func:`predict_dataset` is in :mod:`glissando.evaluation.inference`; :func:`object_metrics` and
:func:`aggregate` in :mod:`glissando.evaluation.records`; :func:`image_results` in
:mod:`glissando.evaluation.results`. Project code imports them from there.
"""

from __future__ import annotations

from glissando.evaluation.inference import predict_dataset
from glissando.evaluation.records import aggregate, object_metrics
from glissando.evaluation.results import image_results
from glissando.evaluation.run import evaluate

__all__ = ["aggregate", "evaluate", "image_results", "object_metrics", "predict_dataset"]
