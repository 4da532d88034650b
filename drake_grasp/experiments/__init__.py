"""Experiments: benchmarks and the paper's evaluations, run through the station."""
