"""The command line of every tool here: a settings dataclass becomes argparse flags whose help is the field's docstring.

``Parser`` is an ``ArgumentParser`` whose errors are one line; ``add_fields(parser, Settings)`` adds one ``--flag``
per field (help = the field's docstring and its default; booleans take exactly true/false/1/0/yes/no),
``build(Settings, namespace)`` makes the dataclass back from the parsed flags, ``guard(main)`` turns a user error
raised anywhere below (a ``ValueError`` such as a bad range, a missing file) into one line ``prog: error: ...`` on
stderr and exit status 2, with no traceback, and ``atomic_write`` writes a file that is whole or absent.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import sys
import textwrap
from typing import Callable

from pasac_lag_hev import cycles

TRUE, FALSE = ("true", "1", "yes"), ("false", "0", "no")


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line (``prog: error: ...``, exit 2), usage left to --help,
    and no abbreviated flags (``explicit`` must see every flag as typed)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **{"allow_abbrev": False, **kwargs})

    def error(self, message: str):
        fail(f"{message} (see --help)", self.prog)


def strict_bool(text: str) -> bool:
    """'true'/'1'/'yes' -> True, 'false'/'0'/'no' -> False (any case); anything else is an error."""
    if text.lower() in TRUE + FALSE:
        return text.lower() in TRUE
    raise argparse.ArgumentTypeError(f"expected one of {'/'.join(TRUE + FALSE)}, got {text!r}")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """{field name: its docstring}: the string literal right below each annotated field of a dataclass and of the
    dataclasses it extends."""
    docs = {}
    for base in reversed([c for c in cls.__mro__ if dataclasses.is_dataclass(c)]):  # a subclass's own doc wins
        body = ast.parse(textwrap.dedent(inspect.getsource(base))).body[0].body
        for node, nxt in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_fields(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = (), choices: dict | None = None,
               groups: dict[str, tuple[str, ...]] | None = None) -> None:
    """One flag per field of dataclass ``cls`` (except ``skip``), typed by its default, documented by its docstring;
    ``choices``: {field: the values it takes}, shown in ``--help``; ``groups``: {title: fields} listed under a heading
    of their own in ``--help``."""
    docs, choices = field_docs(cls), choices or {}
    home = {}
    for title, names in (groups or {}).items():
        group = parser.add_argument_group(title)
        home.update(dict.fromkeys(names, group))
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kw = {"default": default, "help": f"{docs.get(f.name, '')} (default: {default})".strip()}
        if isinstance(default, bool):
            kw.update(type=strict_bool, metavar="BOOL")
        elif isinstance(default, tuple):
            names = "str" in str(f.type)  # a tuple of names may be empty: the flag alone
            kw.update(type=str if names else type(default[0]) if default else float, nargs="*" if names else "+")
        elif default is None:
            kw.update(type=int if "int" in str(f.type) else str)
        else:
            kw.update(type=type(default))
        if f.name in choices:
            kw["choices"] = choices[f.name]
        home.get(f.name, parser).add_argument(flag(f.name), **kw)


def build(cls: type, ns: argparse.Namespace, **overrides):
    """The dataclass ``cls`` from parsed flags (tuples restored), with ``overrides`` on top."""
    kw = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in kw.items()}
    return cls(**{**kw, **overrides})


def explicit(argv: list[str], cls: type) -> set[str]:
    """The field names of ``cls`` whose flags appear in ``argv`` (given by the user, not defaulted)."""
    given = {a.split("=")[0] for a in argv if a.startswith("--")}
    return {f.name for f in dataclasses.fields(cls) if flag(f.name) in given}


def fail(message: str, prog: str | None = None) -> None:
    """Print ``prog: error: message`` on one line and exit with status 2 (a user error)."""
    print(f"{prog or sys.argv[0]}: error: {message}", file=sys.stderr)
    sys.exit(2)


def guard(main: Callable, errors: tuple[type[BaseException], ...] = (ValueError, OSError)) -> Callable:
    """Wrap a CLI ``main``: ``errors`` raised inside it (user errors: bad values, missing or corrupt files) exit 2
    with one line; a KeyboardInterrupt exits 130 with one line (the run's checkpoint says where to resume)."""

    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except errors as exc:
            fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        except KeyboardInterrupt:
            print(f"{sys.argv[0]}: interrupted", file=sys.stderr)
            sys.exit(130)

    return wrapped


def cycles_main(argv: list[str] | None = None) -> None:
    """``python cycles.py [--json]`` (``pasac-lag-cycles``): the statistics of the shipped driving cycles."""
    parser = argparse.ArgumentParser(description="Statistics of the shipped driving cycles.")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    stats = {name: cycles.statistics(cycles.load(name)) for name in cycles.CYCLES}
    if args.json:
        print(json.dumps(stats, indent=2))
        return
    print(f"{'cycle':<16}{'samples':>8}{'dur [s]':>9}{'dist [km]':>11}{'mean [km/h]':>13}{'max [km/h]':>12}{'idle':>7}")
    for name, s in stats.items():
        print(f"{name:<16}{s['samples']:>8}{s['duration_s']:>9.0f}{s['distance_km']:>11.3f}"
              f"{s['mean_kmh']:>13.2f}{s['max_kmh']:>12.2f}{s['idle_share']:>7.1%}")
    print(f"cycles.load also takes {cycles.SYNTHETIC!r} (a 42-sample synthetic cycle for tests), "
          f"'{cycles.MICRO}<k>' (generated micro-trip cycles, k >= 0: the project's validation and mix) and a path to a "
          "time_s,speed_kmh CSV")
