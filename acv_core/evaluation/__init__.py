"""Scoring against ground truth: metrics, regions, the evaluation and the benchmark."""
