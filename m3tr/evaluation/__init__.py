"""Evaluation: MapTR-compatible Chamfer mAP and M3TR's prior-aware mAP^C on Parquet tables.

* :mod:`m3tr.evaluation.resample` batched arc-length resampling of ragged elements
* :mod:`m3tr.evaluation.chamfer`  Chamfer distance of candidate pairs (with exact pruning)
* :mod:`m3tr.evaluation.ap`       greedy matching and all-point-interpolated AP
* :mod:`m3tr.evaluation.evaluate` tables in, results dict out (``evaluate_predictions``,
  ``evaluate_scenario``, ``scenario_entry``)
* :mod:`m3tr.evaluation.config`   the ``evaluate:`` section of ``params.yaml``
* :mod:`m3tr.evaluation.pipeline` one model's metrics file (the evaluation half of the ``model@<model>`` stage)
* :mod:`m3tr.evaluation.inputs`   a user's ground truth and predictions, checked (``m3tr evaluate``)
* :mod:`m3tr.evaluation.cli`      the ``m3tr evaluate`` command
* :mod:`m3tr.evaluation.jit`      numba kernels compiled (and numba imported) on first call

The metric definition and the input rules are in ``docs/evaluation.md``.
"""
