"""Map-prior scenarios: per sample and scenario, which ground-truth instances are in the prior.

* :mod:`m3tr.scenarios.priors`: the 9 prior generators, vectorised over all samples.
* :mod:`m3tr.scenarios.report`: in-prior vs masked counts per scenario and class.
"""
