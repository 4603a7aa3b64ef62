"""Benchmarks behind `cell bench`."""
