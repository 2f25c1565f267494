"""The floor plan (docs/architecture.md#floors): each floor imports only the floors below it.

Every import of the package is read from the source (ast), those inside functions too, so a
lazy import cannot climb a floor unseen. A module may import its own package (`data.sample`
imports `data.types`) and anything on a lower floor; two packages on one floor (data and
models, train and inference, predict and study) never import each other.
"""

import ast
import os
import textwrap

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sphere_jax")

# Lowest first. A name is a module or package under sphere_jax; one floor may hold several.
FLOORS = (
  # plumbing: files, the registries' table type, the command lines' conventions and output
  ("io", "registry", "command_line", "logs", "progress", "compile_cache"),
  ("geometry",),
  ("losses", "testing"),  # testing: SO(3) strategies and checks over geometry, for any floor
  ("config",),
  ("configs", "synthetic"),  # the built-in config files; the procedural dataset
  ("data", "models"),
  ("train", "inference"),
  ("eval",),
  ("predict", "study"),
  ("cli", "invariance"),  # the tools; nothing imports them (invariance: a __main__ alias)
)
# Known exceptions, each with its reason: (importer, imported).
EXCEPTIONS = {
  # `python -m sphere_jax.config FILE` is the config tool's entry point: a __main__ module is
  # run, never imported, so it sits on the tools' floor whatever its folder.
  ("config.__main__", "cli.config"),
  ("invariance.__main__", "cli.invariance"),  # `python -m sphere_jax.invariance`, the same
}
# The plumbing floor's modules form one group: command_line prints through logs.
_GROUPS = {name: "plumbing" for name in FLOORS[0]}


def _floor(top: str) -> int:
  for i, names in enumerate(FLOORS):
    if top in names:
      return i
  raise KeyError(top)


def module_imports(package_dir: str) -> dict[str, set[str]]:
  """{'data.sample': {'data.types', 'geometry.rotations', ...}} of every module under
  `package_dir`, names relative to the package, function-local imports included."""
  name = os.path.basename(package_dir)
  found = {}
  for folder, _, files in os.walk(package_dir):
    for file in files:
      if not file.endswith(".py"):
        continue
      path = os.path.join(folder, file)
      rel = os.path.relpath(path, package_dir)[:-3].replace(os.sep, ".")
      module = rel.removesuffix(".__init__") if rel != "__init__" else ""
      targets = set()
      for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
          names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
          names = [f"{node.module}.{a.name}" for a in node.names]
        else:
          continue
        targets |= {n[len(name) + 1 :] for n in names if n.startswith(name + ".")}
      found[module] = targets
  return found


def violations(package_dir: str) -> list[str]:
  """'importer -> imported (floor i imports floor j)' for each import that breaks the plan."""
  out = []
  for importer, targets in sorted(module_imports(package_dir).items()):
    if not importer:
      continue  # the package's own __init__ imports nothing of it
    top = importer.split(".")[0]
    here = len(FLOORS) - 1 if importer.endswith("__main__") else _floor(top)
    for target in sorted(targets):
      there_top = target.split(".")[0]
      if there_top == top or (importer, _module_of(target)) in EXCEPTIONS:
        continue
      if _GROUPS.get(top) is not None and _GROUPS.get(top) == _GROUPS.get(there_top):
        continue
      there = _floor(there_top)
      if there >= here:
        out.append(f"{importer} -> {target} (floor {here} imports floor {there})")
  return out


def _module_of(target: str) -> str:
  """'cli.config.main' (a name imported from a module) -> 'cli.config'."""
  path = os.path.join(PACKAGE, *target.split("."))
  parts = target.split(".")
  while parts and not (os.path.exists(path + ".py") or os.path.isdir(path)):
    parts = parts[:-1]
    path = os.path.join(PACKAGE, *parts)
  return ".".join(parts)


def test_the_package_keeps_its_floor_plan():
  tops = {name.removesuffix(".py") for name in os.listdir(PACKAGE) if name != "__pycache__"}
  placed = {name for names in FLOORS for name in names}
  assert tops - {"__init__"} <= placed, f"modules on no floor: {tops - {'__init__'} - placed}"
  assert violations(PACKAGE) == []


def test_the_check_finds_an_upward_import_and_a_same_floor_one(tmp_path):
  fake = tmp_path / "sphere_jax"
  files = {
    "geometry/__init__.py": "",
    "geometry/grids.py": "import numpy\n",
    "geometry/bad.py": "def f():\n  from sphere_jax.models import build\n",  # lazy, upward
    "models/__init__.py": "",
    "models/build.py": "from sphere_jax.geometry import grids\n",  # downward: fine
    "data/__init__.py": "",
    "data/reader.py": "import sphere_jax.models.build\n",  # same floor, other package
    "cli/__init__.py": "",
    "cli/train.py": "from sphere_jax.data import reader\n",
  }
  for rel, text in files.items():
    (fake / rel).parent.mkdir(parents=True, exist_ok=True)
    (fake / rel).write_text(textwrap.dedent(text))
  assert violations(str(fake)) == [
    "data.reader -> models.build (floor 5 imports floor 5)",
    "geometry.bad -> models.build (floor 1 imports floor 5)",
  ]
