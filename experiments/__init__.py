"""One-off probes behind the studies in docs/results/; see experiments/README.md."""
