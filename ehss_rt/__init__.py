"""ehss-rt: a Python real-time controller for an electro-hydraulic servo rig."""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
from importlib.machinery import ModuleSpec
from pathlib import Path
from types import ModuleType

__version__ = "0.1.0"

# The repository keeps drivers/ and config/ at its top level (its layout is fixed); an install
# maps them to ehss_rt.drivers and ehss_rt.config_data (pyproject.toml's package-dir). Run from
# the checkout's root instead (`python -m pytest tests` puts ./ehss_rt ahead of any install on
# sys.path), this package is the checkout's, which has neither: the same two names are mapped
# here to the same two folders.
_ROOT = Path(__file__).resolve().parent.parent
_MAPPED = {"ehss_rt.drivers": _ROOT / "drivers", "ehss_rt.config_data": _ROOT / "config"}


class _CheckoutFinder(importlib.abc.MetaPathFinder):
    """Finds ehss_rt.drivers and ehss_rt.config_data in the checkout's top-level folders."""

    def find_spec(self, name: str, path: object = None,
                  target: ModuleType | None = None) -> ModuleSpec | None:
        folder = _MAPPED.get(name)
        if folder is None:
            return None
        return importlib.util.spec_from_file_location(
            name, folder / "__init__.py", submodule_search_locations=[str(folder)])


def _from_a_checkout() -> bool:
    """This file is a checkout's (its pyproject.toml and both folders beside the package), not
    an installed copy (which carries drivers/ inside the package)."""
    return ((_ROOT / "pyproject.toml").is_file()
            and all((folder / "__init__.py").is_file() for folder in _MAPPED.values())
            and not (Path(__file__).parent / "drivers").exists())


if _from_a_checkout() and not any(isinstance(f, _CheckoutFinder) for f in sys.meta_path):
    # appended: an editable install's own finder, ahead of this one, maps the same folders
    sys.meta_path.append(_CheckoutFinder())
