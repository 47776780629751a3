"""Benchmarks that print their figures: `python -m rfidnav.benchmarks.<name> --help`."""
