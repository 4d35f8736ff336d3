"""
Benchmarks that print figures (and ratios against a baseline measured in the same run).

Each module defines ``run_benchmark(args) -> dict``; ``ocr bench <name>`` runs it.
"""
