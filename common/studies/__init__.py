"""Studies over many runs: Monte Carlo experiments, their report, and the benchmark."""
