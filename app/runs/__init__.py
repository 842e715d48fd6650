"""Runs: training, measurement campaigns, label commands, score files and the cluster."""
