"""Command-line tools: bags, benchmarks, training and evaluation."""
