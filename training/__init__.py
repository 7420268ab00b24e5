"""Distributional NCE and its baselines: networks, losses, replay, trainer, evaluation."""
