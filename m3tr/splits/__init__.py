"""Train/val/test splits and their geographic leakage.

* :mod:`m3tr.splits.published`: published split files (one id per line per split).
* :mod:`m3tr.splits.zones`: zone polygons (the ``zones.yaml`` format of Lilja et al.,
  CVPR 2024), the whole-trajectory-inside-a-zone rule, automatic zones for the synthetic world.
* :mod:`m3tr.splits.leakage`: share of val/test samples within 5 m of a training sample.
* :mod:`m3tr.splits.figures`: per-city maps of trajectories coloured by split.
* :mod:`m3tr.splits.pipeline`: all of the above for one dataset (the ``split`` stage).
"""
