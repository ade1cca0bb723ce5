"""The paper's experiments (one module each) and their runner: ``python -m experiments.run --help``."""
