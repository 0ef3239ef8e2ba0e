"""Hyperparameter layering: the algorithm's Config defaults ← trainer/configs/<task>.toml ← --config FILE ← flags.

The folder is `trainer.task_files.configs_dir()`: $GEO_CONFIGS_DIR, else a copy in ./configs, else the
shipped trainer/configs/. `layered` returns the files it read as absolute paths (the
installed copy's under site-packages), which the run's config.json records as `config_files`.

Within a file: `[common]`, then the algorithm's own sections (geo-iql reads `[iql]` then `[geo-iql]`).
A key is either a trainer setting (trainer.settings.Settings) or a field of the algorithm's Config.
`[common]` may hold keys meant for other algorithms (skipped), but not a key no algorithm knows, and
an algorithm's own section not one it does not know, and another algorithm's section no key of no algorithm;
a section no algorithm reads is an error too (a typo must not pass silently). A configs folder with neither `<task>.toml` nor `default.toml` is an
error, not the built-in defaults.

`--set SECTION.KEY=VALUE` (`overrides`) is layered last, over the files: VALUE is a TOML value
(`5`, `true`, `[64, 64]`, `"text"`; a bare word is a string), checked by the same rules, and stricter
for a flag: the section must be one this run reads and the key one it knows, even in `[common]`.
A dedicated flag (`--batch-size`, `--steps`, ...) and `--set` of the same key is an error.
Every value, a flag's too, is coerced by the same rule (trainer.settings.coerce) and range-checked
(check_settings, check_hyperparameters) here, before a run directory exists.
`resolve` also says where each value came from (`sources`), for `--print-config` and config.json.
"""
from __future__ import annotations

import dataclasses
import re
import tomllib
import typing
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from geo_common.errors import UserError
from trainer.algos import CONFIG_SECTIONS, all_hyperparameters
from trainer.settings import DEFAULT_SOURCE, NAMES as SETTINGS, Settings, check_hyperparameters, check_settings, coerce, example, matches
from trainer.task_files import DEFAULT, ENV
from trainer.task_files import configs_dir as _configs_dir

def task_name(dataset: str) -> str:
    """'hopper-medium-replay-v2', '-gen' and '-d4rlsize-gen' → 'hopper-medium-replay'."""
    name = Path(dataset).stem if Path(dataset).suffix else dataset
    return re.sub(r"-(v\d+|(d4rlsize-)?gen)$", "", name)


def task_file(dataset: str, configs_dir: Path | Traversable | None = None) -> Path | Traversable:
    """<task>.toml, else default.toml, in `configs_dir` (default: the lookup's folder)."""
    folder = _configs_dir() if configs_dir is None else configs_dir
    task = f"{task_name(dataset)}.toml"
    for candidate in (folder / task, folder / DEFAULT):
        if candidate.is_file():
            return candidate
    raise UserError(f"{folder} holds neither {task} nor {DEFAULT}, the task files a run reads; point ${ENV} "
                    "at a folder that has them (a copy of trainer/configs/), or unset it")


def _read(path: Path | Traversable) -> dict[str, dict[str, Any]]:
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    for section, table in data.items():
        if not isinstance(table, dict):
            raise UserError(f"{path}: top-level key {section!r} must be inside a [section]")
    return data


SECTIONS = ("common", *dict.fromkeys(s for sections in CONFIG_SECTIONS.values() for s in sections))  # any run's


def _check_section(where: object, section: str) -> None:  # where: a file (a Path, a package's Traversable) or a flag
    if section not in SECTIONS:
        raise UserError(f"{where}: no section [{section}] (known: {', '.join(SECTIONS)})")


def _unknown_key(where: object, section: str, key: str, whose: str, known: set[str]) -> UserError:
    return UserError(f"{where}: [{section}] {key!r} is neither a trainer setting nor {whose} hyperparameter "
                     f"(known: {', '.join(sorted(known))})")


def parse_override(text: str) -> tuple[str, str, Any]:
    """'iql.beta=5' → ('iql', 'beta', 5): SECTION.KEY=VALUE with VALUE a TOML value (a bare word: a string)."""
    head, equals, raw = text.partition("=")
    section, dot, key = head.strip().rpartition(".")
    section, key, raw = section.strip(), key.strip(), raw.strip()
    if not equals or not dot or not section or not key or not raw:
        raise UserError(f"--set {text!r}: expected SECTION.KEY=VALUE, e.g. --set iql.beta=5 or --set common.batch_size=128")
    try:
        value = tomllib.loads(f"value = {raw}")["value"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word, e.g. --set cql.name=foo
    return section, key, value


@dataclasses.dataclass
class Resolved:
    """Every layer applied and checked: the algorithm's Config, the trainer settings, the files read (absolute
    paths), and where each setting and hyperparameter came from ("default", "<file> [section]", "--set ...", "--flag")."""

    algo_cfg: Any
    settings: Settings
    files: list[str]
    sources: dict[str, str]


def resolve(algo: str, algo_config: type, dataset: str, extra: str | Path | None = None, flags: dict | None = None,
            overrides: tuple[str, ...] | list[str] = ()) -> Resolved:
    """Config defaults ← trainer/configs/<task>.toml ← `extra` (--config) ← `overrides` (--set) ← `flags` (never both)."""
    fields = {f.name: f for f in dataclasses.fields(algo_config)}
    algo_values = {name: getattr(algo_config(), name) for name in fields}
    settings = Settings().to_dict()
    sources = {name: DEFAULT_SOURCE for name in (*settings, *algo_values)}

    def put(where: object, key: str, value: Any) -> None:
        if key in settings:
            settings[key] = coerce(where, key, value, example(key))
        else:
            algo_values[key] = coerce(where, key, value, algo_values[key])

    files = [task_file(dataset), *([Path(extra).expanduser().resolve()] if extra else [])]
    mine = {*settings, *fields}
    for path in files:
        data = _read(path)
        for section in data:
            _check_section(path, section)
        for section in ("common", *CONFIG_SECTIONS[algo]):
            for key, value in data.get(section, {}).items():
                if key in mine:
                    put(path, key, value)
                    sources[key] = f"{path} [{section}]"
                elif section != "common":
                    raise _unknown_key(path, section, key, f"a {algo}", mine)
                elif key not in (anyones := {*SETTINGS, *all_hyperparameters()}):
                    raise _unknown_key(path, section, key, "any algorithm's", anyones)
        for section in set(data) - {"common", *CONFIG_SECTIONS[algo]}:  # other algorithms': a typo there fails too
            for key in data[section]:
                if key not in (anyones := {*settings, *all_hyperparameters()}):
                    raise _unknown_key(path, section, key, "any algorithm's", anyones)
    overridden: dict[str, str] = {}
    for text in overrides:
        section, key, value = parse_override(text)
        where = f"--set {text}"
        _check_section(where, section)
        if section != "common" and section not in CONFIG_SECTIONS[algo]:
            reads = ", ".join(f"[{s}]" for s in ("common", *CONFIG_SECTIONS[algo]))
            raise UserError(f"{where}: a {algo} run does not read [{section}] (it reads {reads})")
        if key not in mine:
            raise _unknown_key(where, section, key, f"a {algo}", mine)
        put(where, key, value)
        sources[key] = overridden[key] = where
    for key, value in (flags or {}).items():
        if value is not None:
            flag = ("--no-" if value is False else "--") + key.replace("_", "-")  # as typed: --no-scale-penalty
            if key in overridden:
                raise UserError(f"{flag} and {overridden[key]} both set {key}; give one of them")
            put(flag, key, value)
            sources[key] = flag
    resolved = Resolved(algo_config(**algo_values), Settings(**settings), [str(p) for p in files], sources)
    check_settings(resolved.settings, sources)
    check_hyperparameters(resolved.algo_cfg, sources)
    return resolved


def layered(algo: str, algo_config: type, dataset: str, extra: str | Path | None = None, flags: dict | None = None,
            overrides: tuple[str, ...] | list[str] = ()):
    """(algorithm Config instance, trainer Settings, [files read, as absolute paths]) after every layer."""
    r = resolve(algo, algo_config, dataset, extra, flags, overrides)
    return r.algo_cfg, r.settings, r.files


def from_dict(config_cls: type, values: dict, where: str = "config.json") -> Any:
    """Rebuild a dataclass from its JSON form (config.json): lists back to tuples; unknown keys and values
    not of their field's type (a hand edit) rejected."""
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    unknown = set(values) - set(fields)
    if unknown:
        raise UserError(f"{where} holds {sorted(unknown)}, which {config_cls.__name__} does not know")
    hints = typing.get_type_hints(config_cls)
    for key, value in values.items():
        if not matches(value, hints[key]):
            kind = hints[key].__name__ if isinstance(hints[key], type) else str(hints[key])
            raise UserError(f"{where}: {key} is {value!r}, not {kind}; restore the run's config.json (or start a new run)")
    return config_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
