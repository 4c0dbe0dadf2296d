"""Training from rl-zoo-format YAML: config loading, runs with checkpoints, and the rl-zoo3 launcher."""
