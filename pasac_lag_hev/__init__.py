"""Everything beyond the paper's pieces: the run machinery and CLIs, the report, the baselines, the shield and the
Gymnasium adapter; and, by the same names, the paper's modules: ``from pasac_lag_hev import hev_model, dp, policies``.

In a clone the paper's modules sit at the top, readable beside the paper, and import one another by bare name
(``import hev_model``); ``pasac_lag_hev.hev_model`` is that same module. ``pip install .`` copies them unchanged into
this package (pyproject.toml) and loads each as ``pasac_lag_hev.<name>``, after the ones before it in ``PAPER``, with
the bare names bound only while they load: no generic name (``dp``, ``cycles``, ...) lands in site-packages or stays in
``sys.modules``. Importing the package registers the environment: ``gymnasium.make("pasac_lag_hev:HEVTruck-v0")``."""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
from pathlib import Path

__version__ = "1.0.0"
#: the paper's modules, each after the ones it imports (tests/test_package.py checks the order)
PAPER = ("cycles", "hev_model", "hev_env", "tracks", "pasac_lag", "dp", "evaluation", "reproduce")
_here = Path(__file__).resolve().parent
INSTALLED = (_here / "hev_model.py").is_file()
ROOT = _here if INSTALLED else _here.parent  #: where the paper's modules, data/, results/ and checkpoints/ are


def _load(name: str):
    """``pasac_lag_hev.<name>``: in a clone the top-level module itself; installed, loaded from this folder."""
    if not INSTALLED:
        return importlib.import_module(name)
    saved = {n: sys.modules.pop(n) for n in PAPER if n in sys.modules}  # a user's modules of these names
    try:
        for n in PAPER[:PAPER.index(name) + 1]:
            qualified = f"{__name__}.{n}"
            if qualified not in sys.modules:
                spec = importlib.util.spec_from_file_location(qualified, ROOT / f"{n}.py")
                module = sys.modules[qualified] = importlib.util.module_from_spec(spec)
                try:
                    spec.loader.exec_module(module)
                except BaseException:
                    del sys.modules[qualified]
                    raise
            sys.modules[n] = sys.modules[qualified]  # the bare name, for the modules after it
    finally:
        for n in PAPER:
            sys.modules.pop(n, None)
        sys.modules.update(saved)
    return sys.modules[f"{__name__}.{name}"]


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``import pasac_lag_hev.<paper module>`` (and ``from pasac_lag_hev.dp import ...``): the module ``_load`` gives."""

    def find_spec(self, fullname, path=None, target=None):
        package, _, name = fullname.partition(".")
        return importlib.util.spec_from_loader(fullname, self) if package == __name__ and name in PAPER else None

    def create_module(self, spec):
        module = _load(spec.name.partition(".")[2])
        spec.loader_state = module.__spec__  # the import system sets ``__spec__`` to ``spec``; exec_module puts it back
        return module

    def exec_module(self, module):
        module.__spec__ = module.__spec__.loader_state  # ``_load`` ran it
        setattr(sys.modules[__name__], module.__name__.rpartition(".")[2], module)


if not any(isinstance(f, _Finder) for f in sys.meta_path):
    sys.meta_path.insert(0, _Finder())


def __getattr__(name: str):
    if name in PAPER:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


from pasac_lag_hev import hev_gym  # noqa: E402,F401  (registers HEVTruck-v0 and HEVTruckSafe-v0)
