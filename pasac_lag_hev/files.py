"""Files that say what they are: checkpoints, the training log's columns, JSON settings, and the error a bad one
raises. Every write is atomic (``atomic_write``): an interrupted one leaves the old file whole."""
from __future__ import annotations

import csv
import dataclasses
import errno
import hashlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable

import torch

import pasac_lag_hev

LOG_FIELDS = ("episode", "env_steps", "updates", "wall_s", "return", "cost", "fuel_kg", "soc_final",
              "psi_tm", "psi_omega", "psi_soc", "lam", "alpha", "val_fuel_kg", "val_cost", "val_score", "infeasible",
              "qc_buffer", "qc_policy")
#: columns a shipped log may lack: steps without an admissible action (shielded runs); the round's mean Q_phi
#: (logs written before it was logged)
LOG_DEFAULTS = {"infeasible": 0.0, "qc_buffer": math.nan, "qc_policy": math.nan}


DISK_FULL = 64 * 2**20  # [B] our choice: a failed write with less free space than this is named "disk full"


def atomic_write(path: Path, write: Callable[[str], object], exclusive: bool = False) -> None:
    """``write(tmp)`` to a temporary file beside path, then rename it over path: a failed write leaves no file.
    ``exclusive``: link it to path only if path does not exist at that moment (FileExistsError otherwise), so a
    finished result written meanwhile by another process is never replaced."""
    fd, tmp = tempfile.mkstemp(suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        try:
            write(tmp)
        except Exception as exc:  # torch.save on a full disk raises a RuntimeError ("unexpected pos ...")
            if shutil.disk_usage(path.parent).free < DISK_FULL:
                raise OSError(errno.ENOSPC, f"{path}: the disk is full ({type(exc).__name__} while writing); nothing "
                              "was replaced, free some space and run the command again") from None
            raise
        os.chmod(tmp, 0o644)
        if not exclusive:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(f"{path} exists (written since this command started); pass --force to "
                                      "overwrite it") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def digest(data: bytes) -> str:
    """The first 16 hex digits of the SHA-256 of ``data``: what a file records of another it belongs to."""
    return hashlib.sha256(data).hexdigest()[:16]


def settings(d: dict, cls: type):
    """Saved settings (a manifest's or a checkpoint's ``args``) as the dataclass ``cls``; JSON lists back to tuples,
    names ``cls`` does not know ignored."""
    known = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known})


class CheckpointError(ValueError):
    """A checkpoint or run folder is missing, unreadable, busy or does not match the run's settings."""


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint dict (weights_only), with a clear error for a missing or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt file
        raise CheckpointError(f"checkpoint {path}: not a readable torch checkpoint ({type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or "args" not in ckpt or "actor" not in ckpt:
        raise CheckpointError(f"checkpoint {path}: not a checkpoint of this project (no 'args'/'actor')")
    return ckpt


def nonfinite(tree: dict, prefix: str = "") -> list[str]:
    """The dotted names of the tensors of nested dicts that hold a NaN or an infinity."""
    out = []
    for k, v in tree.items():
        if isinstance(v, dict):
            out += nonfinite(v, f"{prefix}{k}.")
        elif not v.isfinite().all():
            out.append(prefix + k)
    return out


def save(obj: dict, path: Path, exclusive: bool = False) -> None:
    """``torch.save`` atomically; ``exclusive``: only if no file exists at ``path`` when it is written."""
    atomic_write(path, lambda tmp: torch.save(obj, tmp), exclusive=exclusive)


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from None


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=1) + "\n"))


def write_log(path: Path, rows: list[dict]) -> None:
    """The training log: a row per episode, the columns ``LOG_FIELDS``."""
    def write(tmp: str) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            w.writeheader()
            w.writerows(rows)
    atomic_write(path, write)


def show_path(path: Path) -> str:
    """A path relative to the repository where it lies inside it."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(pasac_lag_hev.ROOT))
    except ValueError:
        return str(path)
