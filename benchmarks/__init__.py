"""Benchmarks that print their figures: `python -m benchmarks.<name> --help`."""
