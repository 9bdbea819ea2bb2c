"""The control mathematics: reduced model, predictor (eq. 7), law (eq. 15), mission (eq. 17), stability (Lemma 3).

Pure functions and frozen dataclasses; no I/O.  The public names are
re-exported from :mod:`gcs`.
"""
