"""What is computed from a trained surrogate: evaluation against crude Monte Carlo, reports, figures."""
