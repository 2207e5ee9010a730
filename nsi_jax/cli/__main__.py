"""``python -m nsi_jax.cli``: nsi_jax's commands (without tuning's)."""

from nsi_jax.cli.parser import run

if __name__ == "__main__":
    run()
