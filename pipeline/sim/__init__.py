"""Simulators with known ground truth: synthetic data sets, rendered board views, asynchronous pose streams."""
