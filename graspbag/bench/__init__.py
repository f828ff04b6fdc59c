"""Benchmarks: figures measured in one run and printed, never asserted in tests."""
