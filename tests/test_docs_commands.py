"""Every command the docs print runs today: each `python -m MODULE` names a module that exists, each `geo-* --flag`
and `python -m geo_reproduce[.report] --flag` an option of the real click command (and a value its choices allow),
each `make TARGET [VAR=value]` a Makefile target and variable. Commands are read where the docs show code: fenced and
indented blocks and `inline code`. A dated note may rename a command an old report printed ("`python -m reproduce` is
now `python -m geo_reproduce`"): the file's commands are then checked as renamed."""
from __future__ import annotations

import importlib
import importlib.util
import re
import shlex
from functools import cache
from importlib.metadata import entry_points
from pathlib import Path

import click
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "ARCHITECTURE.md", *sorted((ROOT / "docs").rglob("*.md"))]
CLICK_MODULES = {"geo_reproduce": "geo_reproduce.cli:cli", "geo_reproduce.report": "geo_reproduce.report.__main__:cli",
                 "geo_reproduce.compare_runs": "geo_reproduce.compare_runs:cli", "geo_reproduce.peers": "geo_reproduce.peers:cli",
                 "geo_reproduce.sweep_sepsis_lambda": "geo_reproduce.sweep_sepsis_lambda:cli"}
RENAMED = re.compile(r"`([^`]+)` is now `([^`]+)`")
PYTHON_M = re.compile(r"(?:python3?|/python|\$\(PY\))\s+-m\s+([A-Za-z_][\w.]*)((?:\s+[^\s`]+)*)")
GEO = re.compile(r"(?:^|(?<=[\s`(]))(geo-(?:build|train|data|export|plot))((?:\s+[^\s`]+)*)")
MAKE = re.compile(r"(?:^|(?<=[\s`(]))make\s+([a-z][\w-]*)((?:\s+[A-Z_]+=\S+)*)")
END = re.compile(r"\s(?:\||#|&&|;|→)\s.*")  # where one command ends: a pipe, a comment, the next command, prose


def code_of(text: str) -> list[str]:
    """The lines a markdown file shows as code: fenced blocks, indented blocks, inline spans."""
    found, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif fenced or line.startswith("    "):
            found.append(line.strip())
        else:
            found += re.findall(r"`([^`\n]+)`", line)
    return found


@cache
def console_commands() -> dict[str, click.Command]:
    scripts = {ep.name: ep for ep in entry_points(group="console_scripts") if ep.name.startswith("geo-")}
    return {name: ep.load().command for name, ep in scripts.items()}


@cache
def click_module(module: str) -> click.Command | None:
    spec = CLICK_MODULES.get(module)
    if spec is None:
        return None
    name, attr = spec.split(":")
    return getattr(importlib.import_module(name), attr)


@cache
def makefile() -> tuple[set[str], set[str]]:
    text = (ROOT / "Makefile").read_text()
    return (set(re.findall(r"^([a-z][\w-]*):", text, re.M)), set(re.findall(r"^([A-Z_]+)\s*\??=", text, re.M)))


def option_problems(command: click.Command, words: list[str], where: str) -> list[str]:
    """`words` (what follows the command) against its options: unknown flags, values outside a Choice."""
    if isinstance(command, click.Group) and words and not words[0].startswith("-"):
        sub = command.commands.get(words[0].rstrip(",.;:)"))  # prose in a code span: "(geo-data export, ...)"
        if sub is None:
            return [f"{where}: no subcommand {words[0]!r} (has {', '.join(command.commands)})"]
        command, words = sub, words[1:]
    options = {o: p for p in command.params for o in (*p.opts, *p.secondary_opts)}
    problems = []
    for i, word in enumerate(words):
        flag = word.strip("[]").split("=")[0]
        if not flag.startswith("--") or flag in ("--help", "--version") or flag == "--":
            continue
        if flag not in options:
            problems.append(f"{where}: {flag} is no option of {command.name}")
            continue
        value = word.split("=", 1)[1] if "=" in word else words[i + 1] if i + 1 < len(words) else ""
        choice = options[flag].type
        if isinstance(choice, click.Choice) and re.fullmatch(r"[a-z0-9][a-z0-9-]*", value) and value not in choice.choices:
            problems.append(f"{where}: {flag} {value} is not one of {', '.join(choice.choices)}")
    return problems


def words_of(rest: str) -> list[str]:
    """What follows a command, to where it ends, as a shell splits it (a quoted value is one word)."""
    rest = END.sub("", rest)
    try:
        return shlex.split(rest)
    except ValueError:  # an unbalanced quote in prose
        return rest.split()


def problems_in(path: Path) -> list[str]:
    from geo_reproduce.plan import PROFILES

    text = path.read_text()
    renames = RENAMED.findall(text)
    targets, variables = makefile()
    problems = []
    for line in code_of(text):
        for old, new in renames:
            line = line.replace(old, new)
        where = f"{path.relative_to(ROOT)}: `{line}`"
        for module, rest in PYTHON_M.findall(line):
            module = module.rstrip(".")
            spec = importlib.util.find_spec(module)
            if spec is None or (spec.submodule_search_locations and importlib.util.find_spec(f"{module}.__main__") is None):
                problems.append(f"{where}: no module {module} to run")
            elif (command := click_module(module)) is not None:
                problems += option_problems(command, words_of(rest), where)
        for name, rest in GEO.findall(line):
            problems += option_problems(console_commands()[name], words_of(rest), where)
        for target, assignments in MAKE.findall(line):
            if target not in targets:
                problems.append(f"{where}: no make target {target}")
            for name, value in re.findall(r"([A-Z_]+)=(\S+)", assignments):
                if name not in variables:
                    problems.append(f"{where}: the Makefile has no {name}")
                elif name == "PROFILE" and re.fullmatch(r"[a-z0-9-]+", value) and value not in PROFILES:
                    problems.append(f"{where}: no profile {value}")
    return problems


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_a_doc_prints_exists(path):
    assert problems_in(path) == []


def test_the_check_finds_what_does_not_exist(tmp_path, monkeypatch):
    (tmp_path / "Makefile").write_text((ROOT / "Makefile").read_text())
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    doc = tmp_path / "x.md"
    doc.write_text("    python -m reproduce --profile cpu\n\n`geo-train --stepz 5` and `geo-data fetchh x`, "
                   "`geo-train --precision bf17`, `make reproduc`, `make reproduce PROFILE=cpu-2m`, `make demo STEPS=1`\n")
    found = "\n".join(problems_in(doc))
    for text in ("no module reproduce", "--stepz is no option", "no subcommand 'fetchh'", "bf17 is not one of",
                 "no make target reproduc", "no profile cpu-2m", "the Makefile has no STEPS"):
        assert text in found, found
    doc.write_text("> 2026-12-24: `python -m reproduce` is now `python -m geo_reproduce`.\n\n    python -m reproduce --profile cpu\n")
    assert problems_in(doc) == []
