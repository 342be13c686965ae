"""Benchmarks that print numbers (``poclab bench``): SDF timings and model latencies. Not tests."""
