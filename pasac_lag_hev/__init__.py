"""The project's flat modules as one installed package: ``from pasac_lag_hev import hev_model, dp, policies``.

In a clone the modules sit at the top, readable beside the paper, and import one another by bare name (``import
hev_model``). ``pip install .`` copies them unchanged into this package (pyproject.toml), and importing one loads it
as ``pasac_lag_hev.<name>``, after the modules before it in ``MODULES``; the bare names are bound only while they
load, so no generic name (``dp``, ``cycles``, ``tables``, ...) lands in site-packages or stays in ``sys.modules``,
and a user's own module of such a name neither shadows ours nor is shadowed. Importing the package loads the
environment (``hev_gym``, no torch) and registers it: ``gymnasium.make("pasac_lag_hev:HEVTruck-v0")``."""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
from pathlib import Path

__version__ = "1.0.0"
#: every flat module, each after the ones it imports (tests/test_package.py checks the order)
MODULES = ("cli", "cycles", "hev_model", "hev_env", "shield", "hev_gym", "evaluation", "dp", "baselines", "files",
           "tracks", "pasac_lag", "ensemble", "imitation", "runner", "policies", "tables", "figures", "sweep",
           "reproduce")
_here = Path(__file__).resolve().parent
SOURCE = _here if (_here / "hev_model.py").is_file() else _here.parent  # installed, or the clone this sits in


def _load(name: str):
    """``pasac_lag_hev.<name>`` and the modules before it in ``MODULES``, each loaded once from ``SOURCE``."""
    package = sys.modules[__name__]
    saved = {n: sys.modules.pop(n) for n in MODULES if n in sys.modules}  # a user's modules of these names
    try:
        for n in MODULES[:MODULES.index(name) + 1]:
            qualified = f"{__name__}.{n}"
            if qualified not in sys.modules:
                spec = importlib.util.spec_from_file_location(qualified, SOURCE / f"{n}.py")
                module = sys.modules[qualified] = importlib.util.module_from_spec(spec)
                try:
                    spec.loader.exec_module(module)
                except BaseException:
                    del sys.modules[qualified]
                    raise
                setattr(package, n, module)
            sys.modules[n] = sys.modules[qualified]  # the bare name, for the modules after it
    finally:
        for n in MODULES:
            sys.modules.pop(n, None)
        sys.modules.update(saved)
    return sys.modules[f"{__name__}.{name}"]


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``import pasac_lag_hev.<name>`` (and console scripts, Gymnasium entry points): the module ``_load`` gives."""

    def find_spec(self, fullname, path=None, target=None):
        package, _, name = fullname.partition(".")
        return importlib.util.spec_from_loader(fullname, self) if package == __name__ and name in MODULES else None

    def create_module(self, spec):
        return _load(spec.name.partition(".")[2])

    def exec_module(self, module):
        pass  # ``_load`` ran it


if not any(isinstance(f, _Finder) for f in sys.meta_path):
    sys.meta_path.insert(0, _Finder())


def __getattr__(name: str):
    if name in MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_load("hev_gym")  # registers HEVTruck-v0 and HEVTruckSafe-v0
