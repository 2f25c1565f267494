"""`sphere-jax TOOL [flags]`: the console script, one entry for every tool of sphere_jax/cli/."""

import importlib
import sys

from sphere_jax.cli import TOOLS

USAGE = f"""\
sphere-jax: SpherePose (ICLR 2025) in JAX. usage: sphere-jax TOOL [--flag=value ...]
tools: {", ".join(TOOLS)}
`sphere-jax TOOL --help` lists a tool's flags; `sphere-jax train` trains the CPU default."""


def main(argv: list[str] | None = None) -> int:
  """Runs `sphere_jax.cli.<TOOL>.main` with the rest of the command line."""
  args = list(sys.argv[1:] if argv is None else argv)
  if not args or args[0] in ("-h", "--help", "help"):
    print(USAGE)
    return 0
  tool = args[0].replace("-", "_")
  if tool not in TOOLS:
    print(f"error: unknown tool {args[0]!r}; tools: {', '.join(TOOLS)}", file=sys.stderr)
    return 2
  module = importlib.import_module(f"sphere_jax.cli.{tool}")
  if argv is not None:
    return module.main(args[1:])
  sys.argv = [f"sphere-jax {tool}", *args[1:]]
  return module.main()


if __name__ == "__main__":
  sys.exit(main())
