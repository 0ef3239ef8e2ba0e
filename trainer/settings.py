"""The trainer's settings as one typed object, and every check a run's values get, in one place.

A value reaches a run from a flag, a task file, `--set` or (a resume) config.json; each goes through
`coerce` (its type: TOML's or JSON's value to the field's) and then the range checks here, before any
run directory is made, so no value reaches torch, numpy or gymnasium unchecked. An error names where
the value came from (the flag, "<file> [section]", "--set ...", "config.json").

    Settings            steps, eval_every, batch_size, normalize_reward, max_episode_steps, lambda_base, scale_penalty,
                        shuffle_penalty_seed
    check_settings      ranges of the trainer's settings (λ_base: geo_data.table.valid_lambda_base)
    check_hyperparameters  ranges of an algorithm's Config (learning rates, hidden sizes, rates, counts)
    check_run_options   step counts, episodes, seeds of geo-train's own options
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable

from geo_common.errors import UserError
from geo_common.fields import is_int
from geo_data.table import valid_lambda_base

DEFAULT_SOURCE = "default"  # where a value no file or flag set comes from (trainer.config.resolve's sources)

MAX_COUNT = 2**63 - 1  # step counts live in int64 (checkpoints, torch's schedulers); more is a typo, not a budget
MAX_SEED = 2**64 - 1  # torch.Generator.manual_seed's range (numpy's SeedSequence takes any integer >= 0)
MAX_BATCH = 2**24  # per seed; beyond it the batch alone outgrows any device's memory
CONFIG_JSON = "config.json"


@dataclass(frozen=True)
class Settings:
    """The trainer's settings (task files' keys besides the algorithm's hyperparameters), resolved."""

    steps: int = 1_000_000  # the paper's protocol; short tasks (sepsis) set their own
    eval_every: int = 5_000
    batch_size: int = 256
    # CORL's normalize_reward: r × max_episode_steps / (max episode return − min episode return).
    normalize_reward: bool = False
    max_episode_steps: int = 1000
    lambda_base: float | None = None  # Geo-IQL's λ_base; None keeps the table's own (no rescale), unless a task file sets one
    # Where the reward scale c sits: true, r' = c·(r − P) (the table means the same whatever c); false,
    # r' = c·r − P, the paper's Algorithm 1 run on CORL's already-normalised batches (1/c times stronger).
    scale_penalty: bool = True
    # A control, beyond the paper: P permuted across transitions with this seed (trainer/algos/geo_iql.py,
    # shuffled_penalty), keeping P's values and dropping which (s, a) each belongs to. None: the table's P.
    shuffle_penalty_seed: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """config.json's "settings" (and a run hash's): every field, in this order."""
        return dataclasses.asdict(self)

    @classmethod
    def from_record(cls, values: dict, where: str = CONFIG_JSON) -> Settings:
        """config.json's "settings", coerced as a task file's are; keys a run from before they existed lacks keep
        their defaults (what such a run did)."""
        if unknown := sorted(set(values) - set(NAMES)):
            raise UserError(f"{where}: settings holds {unknown}, which the trainer does not know (known: {', '.join(NAMES)})")
        return cls(**{key: value if value is None and getattr(DEFAULTS, key) is None else coerce(where, key, value, example(key))
                      for key, value in values.items()})  # JSON's null: where None is a setting's value (λ_base's)


NAMES = tuple(f.name for f in dataclasses.fields(Settings))
HINTS = typing.get_type_hints(Settings)
DEFAULTS = Settings()


def example(key: str) -> Any:
    """A value of the setting's type, for coercion: its default, or where that is None (λ_base's, the shuffle
    seed's) a zero of the field's other type."""
    default = getattr(DEFAULTS, key)
    return (0 if int in typing.get_args(HINTS[key]) else 0.0) if default is None else default


def coerce(where: Any, key: str, value: Any, default: Any) -> Any:
    """`value` (TOML's or JSON's) as the type of `default`, or a UserError naming `where`."""
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{where}: {key} must be a list, e.g. {list(default)}, got {value!r}")
        return tuple(value)
    if isinstance(default, bool) != isinstance(value, bool):
        raise UserError(f"{where}: {key} must be {type(default).__name__}, got {value!r}")
    if isinstance(default, int) and not isinstance(default, bool) and isinstance(value, numbers.Integral):
        return int(value)  # numpy's integers from Python callers too
    if isinstance(default, float) and isinstance(value, numbers.Real):
        value = float(value)
    if default is not None and not isinstance(value, type(default)):
        raise UserError(f"{where}: {key} must be {type(default).__name__}, got {value!r}")
    # TOML has nan and inf: a NaN hyperparameter trains until the loss is NaN. Infinite only where the default is.
    if isinstance(value, float) and not math.isfinite(value) and not (isinstance(default, float) and math.isinf(default) and math.isinf(value)):
        raise UserError(f"{where}: {key} must be a finite number, got {value!r}")
    return value


def _fail(sources: dict[str, str], key: str, value: Any, must: str, where: str) -> UserError:
    return UserError(f"{sources.get(key, where)}: {key} must be {must}, got {_shown(value)}")


def _shown(value: Any) -> str:
    return "[" + ", ".join(map(repr, value)) + "]" if isinstance(value, tuple) else repr(value)


def _whole(value: Any, low: int, high: int) -> bool:
    return is_int(value) and low <= value <= high


def check_settings(settings: Settings, sources: dict[str, str], where: str = CONFIG_JSON) -> None:
    """Each setting in its range; `sources` says where each came from (the error's first words), else `where`."""
    for key, high in (("steps", MAX_COUNT), ("eval_every", MAX_COUNT), ("batch_size", MAX_BATCH), ("max_episode_steps", MAX_COUNT)):
        if not _whole(value := getattr(settings, key), 1, high):
            raise _fail(sources, key, value, f"an integer >= 1 and <= {high:,}", where)
    if settings.lambda_base is not None and not valid_lambda_base(settings.lambda_base):
        raise _fail(sources, "lambda_base", settings.lambda_base, "a finite number >= 0", where)
    if settings.shuffle_penalty_seed is not None and not _whole(settings.shuffle_penalty_seed, 0, MAX_SEED):
        raise _fail(sources, "shuffle_penalty_seed", settings.shuffle_penalty_seed, f"an integer from 0 to {MAX_SEED:,}", where)


# Hyperparameter ranges by field name (CORL's names, shared by every algorithm file): which fields, the test, the words.
_RANGES: tuple[tuple[Callable[[str], bool], Callable[[Any], bool], str], ...] = (
    (lambda name: name.endswith("_lr"), lambda v: v > 0, "a number > 0"),
    (lambda name: name.endswith("hidden"), lambda v: all(_whole(h, 1, 2**31 - 1) for h in v), "a list of integers >= 1, e.g. [256, 256]"),
    (lambda name: name in ("discount", "tau", "iql_tau", "soft_target_update_rate"), lambda v: 0 <= v <= 1, "a number in [0, 1]"),
    (lambda name: name in ("target_update_period", "cql_n_actions"), lambda v: 1 <= v <= MAX_COUNT, "an integer >= 1"),
    (lambda name: name in ("cql_temp", "exp_adv_max"), lambda v: v > 0, "a number > 0"),
    # a negative inverse temperature or CQL weight turns its term around: the actor toward the worst advantages,
    # the conservative penalty into an optimistic one
    (lambda name: name in ("beta", "cql_alpha", "alpha_multiplier"), lambda v: v >= 0, "a number >= 0"),
)
_ORDERED = (("log_std_min", "log_std_max"), ("cql_clip_diff_min", "cql_clip_diff_max"))  # a clamp's bounds, low <= high


def check_hyperparameters(cfg: Any, sources: dict[str, str], where: str = CONFIG_JSON) -> None:
    """An algorithm's Config in range: positive learning rates, hidden sizes whole and >= 1, rates in [0, 1], counts >= 1,
    weights >= 0, a clamp's low bound <= its high one."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        for applies, ok, must in _RANGES:
            if applies(f.name) and not ok(value):
                raise _fail(sources, f.name, value, must, where)
    for low, high in _ORDERED:
        if hasattr(cfg, low) and (lo := getattr(cfg, low)) > (hi := getattr(cfg, high)):
            if sources.get(low, DEFAULT_SOURCE) == DEFAULT_SOURCE != sources.get(high, DEFAULT_SOURCE):  # the one given
                raise _fail(sources, high, hi, f">= {low} ({lo!r})", where)
            raise _fail(sources, low, lo, f"<= {high} ({hi!r})", where)


def check_run_options(options: Any, flag: Callable[[str], str]) -> None:
    """geo-train's own counts (a TrainConfig's eval_episodes, checkpoint_every, log_every, eval_max_steps; steps
    and eval_every are Settings) and its seeds: whole numbers in range. `flag(name)` is where a value came from."""
    for name in ("eval_episodes", "checkpoint_every", "log_every", "eval_max_steps"):
        value = getattr(options, name)
        if not (value is None and name == "eval_max_steps") and not _whole(value, 1, MAX_COUNT):
            raise UserError(f"{flag(name)} must be >= 1 and < 2**63, got {value!r}")
    seeds = options.seeds
    if not isinstance(seeds, (list, tuple)) or not seeds or not all(_whole(s, 0, MAX_SEED) for s in seeds) or len(set(seeds)) != len(seeds):
        shown = ",".join(map(str, seeds)) if isinstance(seeds, (list, tuple)) else repr(seeds)
        raise UserError(f"{flag('seeds')} must be distinct integers from 0 to 2**64 - 1, got {shown}")


def matches(value: Any, hint: Any) -> bool:
    """Whether a JSON value fits a dataclass field's type (int, float, bool, str, X | None, tuple[X, ...])."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        return any(matches(value, arg) for arg in typing.get_args(hint))
    if origin is tuple:
        return isinstance(value, (list, tuple)) and all(matches(v, typing.get_args(hint)[0]) for v in value)
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint) if isinstance(hint, type) else True
