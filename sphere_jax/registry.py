"""A name -> entry table that research forks extend with a decorator.

Three parts of the model are chosen by a config string and can be extended without editing the
library: the correspondence loss (`losses.register`, `config.loss.name`), the spherical grid
(`grids.register`, `config.model.grid`) and the image backbone
(`image_features.register_image_backbone`, `config.model.image_features`). Each keeps one
`Registry`; the built-in entries are registered in it like a fork's, so `get` has one path and
`names()` lists built-ins first, then the forks' names in registration order.

Each registry is filed under its config field (`for_field`), and each entry remembers the module
that registered it (`module_of`), so a workdir can record the modules its run needs
(`config.extensions`, sphere_jax/config/extensions.py) without the config layer importing the
model code: a fork's registration imports the registry's module itself, so a registry that was
never imported holds no fork's name.

The shape is big_vision's and CLU's: a decorator that stores a callable under a name, and a
lookup that fails with the list of known names rather than a KeyError.
"""

from collections.abc import Callable

# The registries by the config field they serve, filled as their modules are imported.
_BY_FIELD: dict[str, "Registry"] = {}


def for_field(field: str) -> "Registry | None":
  """The registry of config field `field` ('loss.name', ...), None while its module is unloaded."""
  return _BY_FIELD.get(field)


def how_to_register(field: str, name: str, decorator: str) -> str:
  """The sentence that tells a fork how to make `name` a value of `field`."""
  return (
    f"a fork registers it with @{decorator}({name!r}) in a module of its own and lists that "
    f"module in config.extensions (CONTRIBUTING.md, 'Extending'), so that every command "
    f"imports it before reading {field}"
  )


class Registry[T]:
  """Entries of one kind by name; names are unique and registration order is kept.

  Args:
    what: the kind of entry, for messages, e.g. "loss".
    field: the config field it serves, e.g. "loss.name" (None: a private table).
    decorator: the public decorator's spelling, for messages, e.g. "losses.register".
  """

  def __init__(self, what: str, field: str | None = None, decorator: str = "register"):
    self._what = what
    self._field = field
    self._decorator = decorator
    self._entries: dict[str, T] = {}
    self._modules: dict[str, str] = {}
    if field is not None:
      _BY_FIELD[field] = self

  def register(self, name: str) -> Callable[[T], T]:
    """Decorator that stores its argument under `name` and returns it unchanged.

    Raises:
      ValueError: when `name` is not a non-empty string, or is taken (built-in or registered).
    """
    if not isinstance(name, str) or not name:
      raise ValueError(f"{self._label()}: a name must be a non-empty string, got {name!r}")

    def decorate(entry: T) -> T:
      if name in self._entries:
        raise ValueError(
          f"{self._label()}: {name!r} already exists; taken names: {', '.join(self._entries)}"
        )
      self._entries[name] = entry
      self._modules[name] = getattr(entry, "__module__", None) or "?"
      return entry

    return decorate

  def get(self, name: str) -> T:
    """The entry registered under `name`; ValueError listing every registered name otherwise."""
    if name not in self._entries:
      message = f"unknown {self._label()} {name!r}; choose one of {', '.join(self._entries)}"
      if self._field is not None:
        message += "; " + how_to_register(self._field, name, self._decorator)
      raise ValueError(message)
    return self._entries[name]

  def names(self) -> tuple[str, ...]:
    """Registered names, in registration order (built-ins first)."""
    return tuple(self._entries)

  def module_of(self, name: str) -> str:
    """The `__module__` of the entry registered under `name` (KeyError if none)."""
    return self._modules[name]

  def _label(self) -> str:
    return f"{self._what} (config.{self._field})" if self._field else self._what

  def __contains__(self, name: object) -> bool:
    return name in self._entries

  def __delitem__(self, name: str) -> None:
    """Removes one entry (a test undoing its registration); KeyError when it is not there."""
    del self._entries[name]
    del self._modules[name]
