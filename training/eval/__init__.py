"""Evaluation of trained models and of the corpus: metrics and the shared caption checkers."""
