"""``surge ablate``: the paper's decoder and surface-loss ablations, trained and evaluated under one budget.

* ``variants.py``: what is compared (the variants, their models and losses, the two ablations);
* ``scales.py``: how big (``smoke`` for CI, ``full`` for about 25 minutes of one H100);
* ``runs.py``: one training run per (variant, seed), in its own folder, resumable, done when its
  result JSON is valid;
* ``report.py``: tables (mean and spread over seeds, the paper's numbers where data sets match),
  learning curves and the report JSON, computed from the runs' JSON files;
* ``paper.py``: the paper's ablation tables;
* ``command.py``: the command line.

docs/ablation.md describes the harness, the scale and how to read a result.
"""
