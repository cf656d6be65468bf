"""Every command checks its arguments before it reads, computes or writes anything."""

import pytest

from gtcapture import cli
from gtcapture.cli import wearable


def _forbid(monkeypatch, target, name):
    def called(*a, **k):
        raise AssertionError(f"{name} ran before the arguments were checked")
    monkeypatch.setattr(target, name, called)


@pytest.mark.parametrize("argv, complaint", [
    (["ingest", "{trial}", "--rate", "0"], "--rate"),
    (["ingest", "{trial}", "--max-gap-s", "-1"], "--max-gap-s"),
    (["fuse", "{trial}", "--facing", "sideways"], "--facing"),
    (["fuse", "{trial}", "--beta", "-0.1"], "--beta"),
    (["fit", "{trial}", "--height", "170"], "--height"),
    (["garment", "emulate", "{trial}", "--to", "localhost"], "--to"),
    (["garment", "emulate", "{trial}", "--to", "127.0.0.1:9", "--speed", "0"], "--speed"),
    (["garment", "emulate", "{trial}", "--to", "127.0.0.1:9", "--loss", "2"], "loss"),
    (["receive", "--port", "0", "--out", "{out}", "--duration", "0"], "--duration"),
    (["receive", "--port", "70000", "--out", "{out}"], "--port"),
    (["calibrate", "{session}", "--check", "--stride", "0"], "--stride"),
    (["import-depth", "{session}", "--into", "garage", "{file}"], "board, background or trial:ID"),
    (["import-depth", "{session}", "--into", "board", "--rate", "0", "{file}"], "--rate"),
    (["import-depth", "{session}", "--into", "board", "{file}"], "do not exist"),
])
def test_bad_arguments_are_refused_before_any_work(tmp_path, capsys, monkeypatch, argv, complaint):
    from gtcapture.layout import Session, Trial

    _forbid(monkeypatch, Trial, "open")
    _forbid(monkeypatch, Session, "open")
    _forbid(monkeypatch, Session, "create")
    _forbid(monkeypatch, wearable.receiver, "Receiver")
    names = {"trial": tmp_path / "s" / "trials" / "t", "session": tmp_path / "s", "out": tmp_path / "p.bin",
             "file": tmp_path / "missing.png"}
    argv = [a.format(**{k: str(v) for k, v in names.items()}) for a in argv]
    assert cli.main(argv) == 2
    assert complaint in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written


def test_bvh_positions_refuses_an_existing_output_before_reading(tmp_path, capsys, monkeypatch):
    from gtcapture.cli import bvh as bvh_cli

    _forbid(monkeypatch, bvh_cli, "read_bvh")
    out = tmp_path / "pos.csv"
    out.write_text("earlier\n")
    assert cli.main(["bvh", str(tmp_path / "x.bvh"), "--positions", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_text() == "earlier\n"


def test_every_module_registers_exactly_the_commands_it_is_listed_for():
    import argparse
    import importlib

    for module in set(cli.COMMANDS.values()):
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).register(sub)
        assert set(sub.choices) == {c for c, m in cli.COMMANDS.items() if m == module}, module


def test_a_command_line_imports_only_its_own_command():
    import json
    import subprocess
    import sys
    from pathlib import Path

    # a fresh interpreter each (this one has imported every command already)
    probe = ("import json, sys; from gtcapture.cli import build_parser; build_parser(json.loads(sys.argv[1])); "
             "print(json.dumps([m for m in sys.modules if m.startswith('gtcapture.cli.') or m in ('open3d', 'rerun')]))")
    root = Path(__file__).resolve().parents[1]

    def imported(argv):
        out = subprocess.run([sys.executable, "-c", probe, json.dumps(argv)], cwd=root, check=True,
                             capture_output=True, text=True).stdout
        return set(json.loads(out))

    assert imported(["simulate", "s", "--seconds", "4"]) == {"gtcapture.cli.simulate"}
    assert imported(["garment", "emulate", "t"]) == {"gtcapture.cli.wearable"}
    assert {"gtcapture.cli.fit", "open3d"} <= imported(["fit", "t"])
    every = {f"{m}" for m in cli.COMMANDS.values()} | {"open3d", "rerun"}
    assert every <= imported(["--help"]) and every <= imported(["no-such-command"])
