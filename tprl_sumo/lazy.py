"""Lazy package exports: a package's public names load their module on first use, so importing a light
part (`envs.variants`, `agents.config`, `planning.commands`) does not pull in torch or SUMO."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, table: dict[str, str]) -> Callable[[str], Any]:
    """A module `__getattr__` for `package`: `table` maps a public name to the submodule that defines it
    (`"module"`, or `"module:attribute"` when the public name differs). The value is cached in the package."""

    def __getattr__(name: str) -> Any:
        target = table.get(name)
        if target is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module, _, attribute = target.partition(":")
        value = getattr(importlib.import_module(f"{package}.{module}"), attribute or name)
        setattr(sys.modules[package], name, value)
        return value

    return __getattr__
