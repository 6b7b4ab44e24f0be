"""Evaluation: self-touch metrics, PCA of initial features, success tables, rollouts."""
