"""The shared command line (cli.py): strict booleans, one-line errors, atomic writes."""

import argparse
import os
import shutil
from pathlib import Path

import pytest

from pasac_lag_hev import cli, files


@pytest.mark.parametrize("text, value", [("true", True), ("YES", True), ("1", True), ("false", False),
                                         ("No", False), ("0", False)])
def test_strict_bool_reads_the_six_words(text, value):
    assert cli.strict_bool(text) is value


@pytest.mark.parametrize("text", ["", "y", "2", "on", "truee"])
def test_strict_bool_refuses_anything_else(text):
    with pytest.raises(argparse.ArgumentTypeError, match="expected one of true/1/yes/false/0/no"):
        cli.strict_bool(text)


def test_atomic_write_replaces_whole_or_leaves_the_old_file(tmp_path):
    path = tmp_path / "out.json"
    files.atomic_write(path, lambda tmp: Path(tmp).write_text("first"))
    assert path.read_text() == "first"

    def broken(tmp):
        Path(tmp).write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        files.atomic_write(path, broken)
    assert path.read_text() == "first" and [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_exclusive_write_never_replaces_a_file_written_meanwhile(tmp_path):
    path = tmp_path / "result.npz"

    def write(tmp):  # another process finishes its result while this one is still writing
        path.write_text("the other process's finished result")
        Path(tmp).write_text("mine")

    with pytest.raises(FileExistsError, match="written since this command started"):
        files.atomic_write(path, write, exclusive=True)
    assert path.read_text() == "the other process's finished result" and len(list(tmp_path.iterdir())) == 1
    files.atomic_write(tmp_path / "new.npz", lambda tmp: Path(tmp).write_text("mine"), exclusive=True)
    assert (tmp_path / "new.npz").read_text() == "mine"


def test_guard_turns_a_user_error_into_one_line_and_exit_2(capsys):
    @cli.guard
    def main():
        raise ValueError("--n-soc must be an integer in 2..10000, got 1\nsecond line")

    with pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().endswith("error: --n-soc must be an integer in 2..10000, got 1")


def test_a_write_that_fails_on_a_full_disk_says_so_and_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "result.pt"
    path.write_bytes(b"finished result")

    def torch_save_on_a_full_disk(tmp):
        raise RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 64 vs 0")
    monkeypatch.setattr(files.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 1000, 1000))
    full = r"result.pt: the disk is full \(RuntimeError while writing\); nothing was replaced"
    with pytest.raises(OSError, match=full):
        files.atomic_write(path, torch_save_on_a_full_disk)
    assert path.read_bytes() == b"finished result" and os.listdir(tmp_path) == ["result.pt"]
    monkeypatch.setattr(files.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**12, 0, 10**12))
    with pytest.raises(RuntimeError, match="unexpected pos"):  # space left: the error is not the disk's
        files.atomic_write(path, torch_save_on_a_full_disk)
