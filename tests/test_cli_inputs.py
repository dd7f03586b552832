"""Every command and subcommand of ``cgrs``: ``--help`` works, and one invalid value per flag type
(ints, floats, paths, backend names and other enumerations) ends in exit code 2 with no traceback.

The commands are found by walking the typer application, so a new command or flag is covered
without editing this file. Validation must happen before any work: while these run, building any
backend (a model, an index, a captioner) is an error, and ``--data`` points to a missing path so
that a value that is (rightly) accepted ends at the dataset, not in a run on the demo gallery."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer

import cgrs.cli
from cgrs.cli.app import app
from conftest import run_cli

INVALID = {  # per type: values no flag of that type accepts, or that fail before any work
    "int": ["abc", "-1"],
    "float": ["abc", "nan", "-1"],
    "Path": ["/proc/cgrs-no-such-place/x"],
}
INVALID_STRINGS = {  # str flags naming a backend, a choice or a format: a value none of them takes
    "encoder": "nope:x", "index": "nope", "rescorer": "nope:x", "captioner": "nope:x", "text_encoder": "nope:x",
    "executor": "nope", "normalization": "nope", "normalizations": "nope", "caption_pooling": "nope",
    "stage": "nope", "model": "nope", "device": "tpu", "log_level": "nope", "query": "   ", "ks": "a,b",
    "set_": "no-equals-sign", "option": "no-equals-sign", "split": "no-such-split", "corrupt": "nope",
}


def _commands() -> list[tuple[list[str], object]]:
    assert cgrs.cli.main  # every command module is registered on import
    found = []

    def walk(command, path):
        if hasattr(command, "commands"):
            found.append((path, command))
            for name, sub in command.commands.items():
                walk(sub, [*path, name])
        else:
            found.append((path, command))

    walk(typer.main.get_command(app), [])
    return found


COMMANDS = _commands()
LEAVES = [(path, command) for path, command in COMMANDS if path and not hasattr(command, "commands")]


def _base(command, tmp: Path) -> dict[str, list[str]]:
    """Arguments that make a command runnable but stop it at a missing input: param name -> args."""
    base: dict[str, list[str]] = {}
    for param in command.params:
        names = param.opts
        if param.param_type_name == "argument":
            value = "trees" if param.name == "texts" else str(tmp / f"missing-{param.name}")
            base[param.name] = [value]
        elif param.name == "data":
            base[param.name] = [names[0], str(tmp / "missing-data")]
        elif param.name == "queries" and param.required:
            base[param.name] = [names[0], str(tmp / "missing-queries.txt")]
        elif param.name == "cache_dir":
            base[param.name] = [names[0], str(tmp / "cache")]
    return base


def _invalid(param) -> list[str]:
    kind = param.bare_type()
    if kind in INVALID:
        return INVALID[kind]
    if kind in ("str", "list[str]") and param.name in INVALID_STRINGS:
        return [INVALID_STRINGS[param.name]]
    return []


@pytest.mark.parametrize("path", [path for path, _ in COMMANDS], ids=lambda p: " ".join(p) or "cgrs")
def test_help(path):
    result = run_cli([*path, "--help"])
    assert result.code == 0 and "Usage" in result.stdout and "Traceback" not in result.output, result.output


@pytest.fixture
def no_backend_is_built(monkeypatch):
    """Building any backend fails the run loudly (a traceback): validation comes before any model."""
    from cgrs.captioners import CAPTIONERS
    from cgrs.encoders import ENCODERS, RESCORERS
    from cgrs.index import INDEXES
    from cgrs.text import TEXT_ENCODERS

    for registry in (ENCODERS, RESCORERS, INDEXES, CAPTIONERS, TEXT_ENCODERS):
        def refuse(*args, _registry=registry, **kwargs):
            raise RuntimeError(f"test: a {_registry.role} was built ({args!r}) before the flags were checked")

        monkeypatch.setattr(registry, "create", refuse)


@pytest.mark.parametrize("path, command", LEAVES, ids=[" ".join(p) for p, _ in LEAVES])
def test_one_invalid_value_per_flag_and_no_traceback(path, command, tmp_path, no_backend_is_built):
    base = _base(command, tmp_path)
    failures, runs = [], 0
    for param in command.params:
        if param.param_type_name != "option" or getattr(param, "is_flag", False):
            continue
        for value in _invalid(param):
            args = [*path]
            for name, part in base.items():
                if name != param.name:
                    args += part
            args += [param.opts[0], value]
            result = run_cli(args)
            runs += 1
            if "Traceback" in result.output or result.code != 2:
                failures.append(f"cgrs {' '.join(args)} -> exit {result.code}\n{result.output[-1500:]}")
    assert runs, f"no flag of {' '.join(path)} was tried"
    assert not failures, "\n\n".join(failures)
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("shard-*"))
