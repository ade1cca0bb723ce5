"""``python -m sva_jax.eval``: see sva_jax/eval/cli.py."""

from sva_jax.eval.cli import main

if __name__ == "__main__":
    main()
