"""Runnable experiments around cartq_jax: sweeps, the paper reproduction,
benchmarks and rendering. All file I/O, plots and progress live here."""
