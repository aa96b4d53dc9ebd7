"""Pretraining of the small backbones the ``small`` profile loads (corpus, recipes, weights, probe).

Everything here is a mechanism study at small scale: models of a few million parameters trained for minutes
on frames of the twelve tasks, never the paper's web-scale models.
"""
