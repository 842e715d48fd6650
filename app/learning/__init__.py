"""Learning the surrogate: preprocessing, the GP model, the active loop and its configs.

Imports only :mod:`app.domain`.
"""
