"""Lazy package attributes: ``import scanctl`` stays light, the names load on first use.

A package ``__init__`` lists each public name with the module it comes from; PEP 562's module
``__getattr__`` imports that module the first time the name is used (as scikit-fem loads its
optional dependencies lazily), so importing the package never pulls in Zenoh, Rerun or the FE
assembly until a script needs them.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, table: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for a package whose names ``table`` maps to their modules.

    Parameters
    ----------
    package : the package's ``__name__`` (for the error message).
    table : public name -> absolute module that defines it.
    """
    def __getattr__(name: str) -> Any:
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    def __dir__() -> list[str]:
        return sorted(table)

    return __getattr__, __dir__
