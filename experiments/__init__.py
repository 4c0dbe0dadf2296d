"""Per-task experiments on the shared evaluation protocol: critics trained over seeds, filters chosen on validation
episodes and measured on test episodes, probes of what a representation carries. Each writes its results into
``benchmarks/results/`` (with the machine's CPU) through :func:`benchmarks.common.save`; the speed benchmarks are
in ``benchmarks/``."""
