"""`python -m pointvla_jax.serve` (= `pointvla-serve`); the main lives in pointvla_jax/cli/serve.py."""

from pointvla_jax.cli.serve import main

if __name__ == "__main__":
    main()
