"""One decorator per kind: `@register_method("name")`, `@register_suite("name")`.

Third-party packages register through entry points (groups `diffrl_bench.methods` and
`diffrl_bench.suites`); an entry point names a module (importing it runs the decorator) or a class.
"""

from __future__ import annotations

import difflib
import importlib
import os
import pkgutil
from importlib.metadata import entry_points
from typing import Any

from bench.errors import UserError


class Registry:
    def __init__(self, kind: str, builtin_package: str, entry_point_group: str):
        self.kind = kind
        self._items: dict[str, Any] = {}
        self._package = builtin_package
        self._group = entry_point_group
        self._loaded = False

    def register(self, name: str):
        def deco(cls):
            if name in self._items and self._items[name] is not cls:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            cls.name = name
            self._items[name] = cls
            return cls

        return deco

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        pkg = importlib.import_module(self._package)
        for info in pkgutil.iter_modules(pkg.__path__):
            if not info.name.startswith("_"):
                importlib.import_module(f"{self._package}.{info.name}")
        # Plug-in modules named in $DIFFRL_BENCH_PLUGINS (comma-separated) register without packaging;
        # Ray workers inherit the variable, so they see the same registry as the driver.
        for mod in filter(None, (m.strip() for m in os.environ.get("DIFFRL_BENCH_PLUGINS", "").split(","))):
            importlib.import_module(mod)
        for ep in entry_points(group=self._group):
            obj = ep.load()
            if isinstance(obj, type) and getattr(obj, "name", None) not in self._items:
                self.register(ep.name)(obj)

    def names(self) -> list[str]:
        self._load()
        return sorted(self._items)

    def get(self, name: str):
        self._load()
        if name not in self._items:
            close = difflib.get_close_matches(name, self._items, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise UserError(f"unknown {self.kind} {name!r}; known: {', '.join(self.names())}.{hint}")
        return self._items[name]

    def parse_list(self, text: str) -> list[str]:
        """'a,b' or 'all' -> names, each validated; an empty list is an error."""
        names = self.names() if text.strip() == "all" else [t.strip() for t in text.split(",") if t.strip()]
        if not names:
            raise UserError(f"empty {self.kind} list; give names separated by commas, or 'all'")
        for n in names:
            self.get(n)
        return list(dict.fromkeys(names))


# Every module in the `methods` and `suites` packages is imported on first lookup, so adding a
# method or a suite is one file with one decorated class.
METHODS = Registry("method", "methods", "diffrl_bench.methods")
SUITES = Registry("suite", "suites", "diffrl_bench.suites")

register_method = METHODS.register
register_suite = SUITES.register
