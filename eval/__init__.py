"""Evaluation: time alignment of the two systems, error metrics, tables, figures and rerun logging."""
