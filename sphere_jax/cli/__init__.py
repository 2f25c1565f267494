"""The command-line tools, one module each: `python -m sphere_jax.cli.<tool>` (absl flags,
sphere_jax/command_line.py's convention)."""
