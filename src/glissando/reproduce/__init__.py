"""The paper's claims tested on the synthetic benchmark (``glissando reproduce``).

- :mod:`glissando.reproduce.benchmark`: the dataset, base config, variants, budget curve, plan and
  the paper's figures;
- :mod:`glissando.reproduce.runner`: training and evaluating the plan's runs, resumably, into
  small metrics records;
- :mod:`glissando.reproduce.tables`: the tables and claim verdicts generated from the records.
"""
