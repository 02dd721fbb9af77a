"""Lazy package exports (PEP 562): a package's public names are imported on first use.

A package ``__init__`` that re-exports names from its modules imports every one
of them, and all they import, as soon as anything in the package is used: the
model's numpy for ``sysid-jms --help``, scipy for ``sysid-jms info``. With
:func:`lazy_exports` the package only records where each name lives, and
``from package import name`` (or ``package.name``) imports that module the
first time the name is asked for::

    __getattr__, __dir__, __all__ = lazy_exports(__name__, {".parameters": ("preset",)})
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, modules: Mapping[str, Iterable[str]]
) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """Return a package's module ``__getattr__``, ``__dir__`` and ``__all__`` for lazy names.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    modules : mapping of str to iterable of str
        For each module, relative to the package (``".parameters"``), the names
        it exports through the package.

    Returns
    -------
    (callable, callable, list of str)
        ``__getattr__(name)``, which imports the module that holds ``name``,
        keeps the value in the package (so it is looked up once) and returns
        it, raising AttributeError for any other name; ``__dir__()``; and the
        names, sorted, for ``__all__``.

    Notes
    -----
    A name must not be the name of one of the package's modules: once that
    module is imported, the package's attribute is the module, and
    ``__getattr__`` is never asked.
    """
    where = {name: module for module, names in modules.items() for name in names}

    def __getattr__(name: str) -> Any:
        try:
            module = where[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(importlib.import_module(module, package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(where))

    return __getattr__, __dir__, sorted(where)
