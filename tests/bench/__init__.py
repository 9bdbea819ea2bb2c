"""Benchmarks, run by hand (``python -m tests.bench.bench_sim`` etc.); pytest does not collect them."""
