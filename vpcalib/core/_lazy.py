"""Lazy package attributes (the scikit-image / lazy_loader pattern).

A package's ``__init__`` lists which module defines each public name; the
module is imported on first access, so ``import vpcalib.photos`` does not
pull OpenCV in and ``vpcalib table`` starts without matplotlib or emcee.
"""
from __future__ import annotations

import importlib

__all__ = ["attach"]


def attach(package: str, exports: dict[str, str]):
    """``(__getattr__, __dir__, __all__)`` for ``package``.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    exports : dict of str to str
        Public name -> the submodule (relative to ``package``) that defines it.
    """
    names = sorted(exports)

    def __getattr__(name: str):
        if name in exports:
            value = getattr(importlib.import_module(f"{package}.{exports[name]}"), name)
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return names

    return __getattr__, __dir__, names
