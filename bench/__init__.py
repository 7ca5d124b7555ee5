"""Benchmarks that print figures (``python -m bench.NAME [--quick]``) and the experiments mirroring the paper."""
