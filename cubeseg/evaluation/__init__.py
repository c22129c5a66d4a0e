"""Evaluation: the paper's tables, the report's figures and runtimes."""
