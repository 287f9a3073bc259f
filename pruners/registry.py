"""The one registry shape of every pluggable kind (pruners here; backends, envs and dataset loaders use the same
class), and the pruner registry (names = `conf/pruner/<name>.yaml` stems = output folder prefixes)."""

from __future__ import annotations

from typing import Callable, TypeVar

T = TypeVar("T")


class Registry:
    """Names -> registered objects of one `kind`. `register(name)` is a decorator that refuses a duplicate name
    and, with `base`, anything but a subclass of it (with `set_name`, the class's `name` becomes its registry
    name); `get(name)` raises a `KeyError` listing the valid names."""

    def __init__(self, kind: str, base: type | None = None, set_name: bool = False):
        self.kind, self.base, self.set_name = kind, base, set_name
        self.entries: dict[str, object] = {}

    def register(self, name: str) -> Callable[[T], T]:
        def deco(obj: T) -> T:
            if self.base is not None and not (isinstance(obj, type) and issubclass(obj, self.base)):
                base = f"{self.base.__module__}.{self.base.__qualname__}"
                raise TypeError(f"register_{self.kind}({name!r}) takes a {base} subclass, got {obj!r}")
            if name in self.entries:
                raise ValueError(
                    f"{self.kind} {name!r} is already registered by {getattr(self.entries[name], '__qualname__', '?')}"
                )
            if self.set_name:
                obj.name = name
            self.entries[name] = obj
            return obj

        return deco

    def names(self) -> list[str]:
        """Registered names, sorted."""
        return sorted(self.entries)

    def get(self, name: str):
        if name not in self.entries:
            raise KeyError(f"unknown {self.kind} {name!r}; valid names: {', '.join(self.names())}")
        return self.entries[name]


PRUNERS = Registry("pruner", set_name=True)
register_pruner = PRUNERS.register
list_pruners = PRUNERS.names


def build_pruner(name: str, **kwargs):
    """Instantiate the pruner `name`; `None`-valued kwargs are dropped (the class default applies)."""
    return PRUNERS.get(name)(**{k: v for k, v in kwargs.items() if v is not None})
