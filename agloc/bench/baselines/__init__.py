"""Reference baselines for the benchmark (methods that need no learning and run on a CPU)."""
