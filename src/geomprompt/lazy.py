"""Lazy package attributes (PEP 562): a package's ``__init__`` names what it exports and the
submodule that defines each, and the submodule is imported on first use (so that
``geomprompt --help`` and light imports do not load torch)."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any

__all__ = ["lazy_attributes"]


def lazy_attributes(
    package: str, where: Mapping[str, str], names: Iterable[str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: attribute ``name`` comes from
    ``package.<where[name]>``; ``__dir__`` lists ``names`` (the package's ``__all__``)."""
    listed = sorted(names)

    def __getattr__(name: str) -> Any:
        if name in where:
            return getattr(importlib.import_module(f"{package}.{where[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return listed

    return __getattr__, __dir__
