"""The commands and examples in the documentation run as printed.

* Every project command in a ```bash block of README.md and docs/*.md, and every inline
  `python -m ...` / `bash run.sh ...` span outside code blocks that is a complete command (no
  `<placeholder>`, `[optional]`, `...` or UPPER-CASE synopsis word), is parsed by the command's
  own parser, in this process, without running it (a dry run): a stale preset, flag or value
  fails here. `python -m MODULE` and `python PATH.py` go through the module's ``cli(args)`` (its
  tyro command line parsed and checked, nothing run; for the recipe, preset + flags -> a validated
  config) or, for a script still on argparse, its ``main(argv)`` with argparse stopped right after
  parsing; `bash run.sh train ARGS` is `recipes.train` (with run.sh's own default when ARGS is
  empty); `bash run.sh test ARGS` checks that every `-m` marker is registered. Every other line
  of a bash block must be one of the known external commands below: an unrecognised line fails
  rather than being skipped.
* Every ```python block of README.md and docs/guide.md is executed (in a fresh namespace, in a
  temporary directory); blocks that build a Fetch env are marked `mujoco` and skipped when
  MuJoCo is not installed.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import re
import shlex
import sys
import tomllib
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
COMMAND_DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PYTHON_DOCS = [ROOT / "README.md", ROOT / "docs" / "guide.md"]
# external tools the docs show; their own CLIs are not ours to check
EXTERNAL = ("python3.11 -m venv", ".venv/bin/python -m pip", "python -m pip", ".venv/bin/mlflow", "mlflow ")
PYTHON = re.compile(r"^(?:python3?(?:\.\d+)?|\.venv/bin/python)$")
FENCE = re.compile(r"^```(\w*)\s*$")
SYNOPSIS = re.compile(r"<[^>]*>|\[|\.\.\.|(?:^|\s)[A-Z][A-Z0-9_]*(?=\s|$)")  # <x>, [opt], ..., a PLACEHOLDER word
NEEDS_MUJOCO = re.compile(r"Fetch\w*-v\d|make_fetch_env|FetchEnv|gymnasium_robotics|mujoco")
HAS_MUJOCO = all(importlib.util.find_spec(m) is not None for m in ("mujoco", "gymnasium_robotics"))


def _blocks(path: Path) -> list[tuple[str, int, str]]:
    """``(language, first line number, text)`` of every fenced block of ``path``."""
    out, lang, start, body = [], None, 0, []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        fence = FENCE.match(line.strip())
        if lang is None and fence:
            lang, start, body = fence.group(1), n + 1, []
        elif lang is not None and line.strip() == "```":
            out.append((lang, start, "\n".join(body)))
            lang = None
        elif lang is not None:
            body.append(line)
    assert lang is None, f"{path}: the block opened at line {start - 1} is not closed"
    return out


def _prose(path: Path) -> str:
    """``path`` with its fenced blocks blanked out (line numbers kept)."""
    lines, inside = path.read_text().splitlines(), False
    for i, line in enumerate(lines):
        if FENCE.match(line.strip()) or (inside and line.strip() == "```"):
            inside = not inside
            lines[i] = ""
        elif inside:
            lines[i] = ""
    return "\n".join(lines)


def _bash_commands(path: Path) -> list[tuple[str, str]]:
    """``(where, command line)`` of every line of the bash blocks, continuations joined, comments cut."""
    out = []
    for lang, start, text in _blocks(path):
        if lang not in ("bash", "sh", "console", "shell"):
            continue
        for n, line in enumerate(text.replace("\\\n", " ").splitlines()):
            argv = shlex.split(line, comments=True)
            if argv:
                out.append((f"{path.relative_to(ROOT)}:{start + n}", shlex.join(argv)))
    return out


def _inline_commands(path: Path) -> tuple[list[tuple[str, str]], list[str]]:
    """Inline code spans that are commands: ``(checked, synopses skipped)``."""
    checked, skipped = [], []
    text = _prose(path)
    for m in re.finditer(r"`([^`]+)`", text):
        span = " ".join(m.group(1).split())
        if not re.match(r"(?:python3? -m |\.venv/bin/python -m |bash run\.sh )", span) or span.startswith("python -m pip"):
            continue
        where = f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}"
        if SYNOPSIS.search(span):
            skipped.append(f"{where}: {span}")
        else:
            checked.append((where, span))
    return checked, skipped


def _all_commands() -> list[tuple[str, str]]:
    out = []
    for path in COMMAND_DOCS:
        out += _bash_commands(path)
        out += _inline_commands(path)[0]
    return out


class _Parsed(Exception):
    """Raised by the patched argparse once a command line parsed: the command does not run."""


@contextlib.contextmanager
def _argparse_stops_after_parsing():
    real = argparse.ArgumentParser.parse_args

    def parse_args(self, args=None, namespace=None):
        real(self, args, namespace)  # exits with status 2 on a bad command line
        raise _Parsed

    argparse.ArgumentParser.parse_args = parse_args
    try:
        yield
    finally:
        argparse.ArgumentParser.parse_args = real


@contextlib.contextmanager
def _inputs_stand_in():
    """The recipe's validation also checks that the files a command reads exist (its demo set, the
    checkpoint to start from, the run to resume): those are the reader's, not the docs'. Each is
    replaced by an existing stand-in while the config is validated; every other check applies."""
    import dataclasses
    import tempfile

    from recipes.config import Config

    real = Config.validate

    def validate(cfg):
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "run").mkdir()
            (Path(tmp) / "demos").mkdir()
            (Path(tmp) / "actor.pt").touch()
            stand_in = dataclasses.replace(
                cfg,
                demo=dataclasses.replace(cfg.demo, path=cfg.demo.path and str(Path(tmp) / "demos")),
                agent=dataclasses.replace(cfg.agent, init_actor=cfg.agent.init_actor and str(Path(tmp) / "actor.pt")),
                log=dataclasses.replace(cfg.log, out_dir=tmp, resume=cfg.log.resume and "run"),
            )
            real(stand_in)

    Config.validate = validate
    try:
        yield
    finally:
        Config.validate = real


def _run_sh_default_train_args() -> list[str]:
    """The preset and flags `bash run.sh train` uses when given none (read from run.sh itself)."""
    m = re.search(r"if \[ \$# -eq 0 \]; then set -- (.+?); fi", (ROOT / "run.sh").read_text())
    assert m, "run.sh: no default for 'train' found"
    return shlex.split(m.group(1))


def _load_script(path: Path):
    """``path`` imported as a module (not ``__main__``: it runs nothing), kept in ``sys.modules`` so
    that tyro finds its dataclasses' source (field docstrings) and resolves their annotations."""
    name = f"docs_dry_run_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _dry_run(argv: list[str], where: str) -> None:
    """Parses ``argv`` (a command as typed) with the parser of the program it names, running nothing."""
    if argv[:2] == ["bash", "run.sh"]:
        sub, args = (argv[2] if len(argv) > 2 else None), argv[3:]
        if sub == "train":
            return _dry_run(["python", "-m", "recipes.train", *(args or _run_sh_default_train_args())], where)
        if sub == "test":
            ini = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
            markers = {m.split(":")[0] for m in ini["markers"]}
            for flag, expr in zip(args, args[1:]):
                if flag == "-m":
                    unknown = set(re.findall(r"\w+", expr)) - {"and", "or", "not"} - markers
                    assert not unknown, f"{where}: run.sh test -m {expr!r}: markers {sorted(unknown)} are not registered"
            return None
        pytest.fail(f"{where}: run.sh has no subcommand {sub!r} (train, test)")
    while argv and re.match(r"^[A-Za-z_][A-Za-z0-9_]*=", argv[0]):  # MUJOCO_GL=egl python -m ...
        argv = argv[1:]
    assert PYTHON.match(argv[0]), f"{where}: not a project command: {shlex.join(argv)}"
    if argv[1] == "-m":
        name, args = argv[2], argv[3:]
        module = importlib.import_module(name)
    else:
        path, args = ROOT / argv[1], argv[2:]
        assert path.is_file(), f"{where}: no script {argv[1]}"
        module = _load_script(path)
        name = argv[1]
    if not args and where != "help":  # a bare `python -m MODULE` names the program: its --help must work
        args = ["--help"]
    if hasattr(module, "cli"):  # the command line parsed and checked, nothing built or run
        with _inputs_stand_in():
            module.cli(args)
        return None
    assert hasattr(module, "main"), f"{where}: {name} has neither cli(args) nor main(argv)"
    old_argv = sys.argv
    sys.argv = [name, *args]
    try:
        with _argparse_stops_after_parsing(), pytest.raises(_Parsed):
            module.main(args) if module.main.__code__.co_argcount else module.main()
    finally:
        sys.argv = old_argv


COMMANDS = _all_commands()


def test_the_docs_have_commands_to_check():
    """The extraction finds the commands (a broken extractor must not pass by checking nothing)."""
    wheres = {w.split(":")[0] for w, _ in COMMANDS}
    assert {"README.md", "docs/results.md"} <= wheres, wheres
    assert sum(c.startswith("python -m recipes.train") for _, c in COMMANDS) >= 5
    assert any(c.startswith("bash run.sh train") for _, c in COMMANDS)


@pytest.mark.parametrize("where,command", COMMANDS, ids=[w for w, _ in COMMANDS])
def test_documented_command_parses(where, command):
    if command.startswith(EXTERNAL):
        return
    try:
        _dry_run(shlex.split(command), where)
    except SystemExit as err:  # argparse / tyro / the recipe's validation said no (or a documented --help)
        if err.code not in (0, None):
            pytest.fail(f"{where}: `{command}` is refused by its parser (exit status {err.code})")


def test_inline_synopses_are_only_synopses():
    """Inline spans skipped as synopses hold a placeholder; listed here so none is skipped by mistake."""
    for path in COMMAND_DOCS:
        for entry in _inline_commands(path)[1]:
            assert SYNOPSIS.search(entry.split(": ", 1)[1]), entry


@pytest.mark.parametrize(
    "module",
    sorted(
        {
            "recipes.train",
            "recipes.sync",
            "recipes.evaluate",
            "recipes.report",
            "recipes.plot",
            "demos.collect",
            "demos.render",
            "demos.env_speed",
            "envs.speed",
        }
    ),
)
def test_help_exits_cleanly(module, capsys):
    argv = ["python", "-m", module, *(["push-her"] if module == "recipes.train" else []), "--help"]
    with pytest.raises(SystemExit) as exit_:
        _dry_run(argv, "help")
    assert exit_.value.code == 0 and "usage" in capsys.readouterr().out.lower()


def _python_blocks() -> list:
    out = []
    for path in PYTHON_DOCS:
        for lang, start, text in _blocks(path):
            if lang != "python":
                continue
            where = f"{path.relative_to(ROOT)}:{start}"
            marks = [pytest.mark.mujoco] if NEEDS_MUJOCO.search(text) else []
            out.append(pytest.param(where, text, marks=marks, id=where))
    return out


@pytest.mark.parametrize("where,code", _python_blocks())
def test_python_example_runs(where, code, tmp_path, monkeypatch):
    if NEEDS_MUJOCO.search(code) and not HAS_MUJOCO:
        pytest.skip("needs MuJoCo and gymnasium-robotics")
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        exec(compile(code, where, "exec"), {"__name__": "__docs__"})
    finally:
        torch.set_num_threads(threads)
