"""geo-train's options as one typed object (TrainConfig), and the values geo-train's and geo-export's choices
accept. Torch-free, like everything the commands' decorators read, so `--help` answers without loading torch."""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

from geo_common.errors import UserError
from geo_common.fields import checked_fields
from geo_data.transitions import Transitions
from trainer.settings import NAMES as SETTING_NAMES

PRECISIONS = ("fp32", "bf16", "bf16-tensors")  # what a network computes in (trainer/nets.py)
# What --precision accepts: bf16 resolves to one of the two bf16 PRECISIONS per machine; bf16-tensors is that path on
# every machine (a run's hash that names it is the same wherever it is computed).
REQUESTS = ("auto", "fp32", "bf16", "bf16-tensors")
FORMATS = ("torchscript", "onnx")  # what geo-export writes (trainer/policy.py)
EMPTY_REFUSED = ("penalties", "dataset", "env", "algo", "out", "resume", "config")  # run_name: refused by its own rule


@dataclass
class TrainConfig:
    """Every `geo-train` option. None means: from the table / dataset / trainer/configs/<task>.toml."""

    penalties: str | None = None  # geo-build table; names its dataset
    dataset: str | Transitions | None = None  # name, path, or Transitions in memory; default: the table's geo.dataset
    env: str | None = None  # evaluation env id, or "none"; default from the dataset
    algo: str | None = None  # geo-iql | iql | bc | cql; default geo-iql with a table, else iql
    steps: int | None = None  # default: the task file's, else 1M (the paper's protocol)
    seeds: tuple[int, ...] = (0,)
    eval_every: int | None = None  # default: the task file's, else 5000
    eval_episodes: int = 10
    eval_max_steps: int | None = None  # cap on evaluation episode length; default: the env's own
    device: str = "auto"  # auto | cpu | cuda[:i]
    out: str | None = None  # run directory; default artifacts/runs/<dataset>/<algo>/<timestamp>/
    resume: str | None = None  # continue this run directory (its own config.json)
    lambda_base: float | None = None  # rescale the table's P to this λ_base (P is linear in it); None: the task
    # file's [geo-iql] lambda_base where it sets one (each shipped <task>.toml does), else the table's own
    scale_penalty: bool | None = None  # r' = c·(r − P) (true) or c·r − P (false, the paper's Algorithm 1); default: task file
    batch_size: int | None = None
    checkpoint_every: int = 50_000
    log_every: int = 1_000
    config: str | None = None  # a TOML file layered over trainer/configs/<task>.toml
    progress: bool = True
    threads: int | None = None  # torch CPU threads; None: one on a CPU (never oversubscribed). Results are exact per count.
    precision: str = "fp32"  # a REQUESTS entry, resolved per machine by trainer.nets.effective_precision;
    # config.json's "precision" is what the run computed in on its machine
    overrides: tuple[str, ...] = ()  # --set SECTION.KEY=VALUE, layered over trainer/configs/<task>.toml and `config`
    logger: tuple[str, ...] = ("csv",)  # csv (metrics.csv, always), optionally tensorboard (DIR/tensorboard/seed_<s>/), wandb
    run_name: str | None = None  # the default run directory's last component instead of a timestamp

    def __post_init__(self) -> None:
        """Each option checked against its annotation (a UserError naming it); a list, or one seed or logger
        name, for a tuple option becomes the tuple."""
        for name, value in checked_fields(self).items():
            setattr(self, name, value)
        # An empty string is an unset shell variable, never "not given": penalties="" would train IQL, not Geo-IQL.
        if empty := [name for name in EMPTY_REFUSED if getattr(self, name) == ""]:
            raise UserError(f"--{empty[0].replace('_', '-')} is empty (''): give a value, or leave it out")
        if self.threads is not None and self.threads < 1:  # 0 would mean the default, -2 fail inside torch
            raise UserError(f"--threads must be >= 1, got {self.threads}")

    def named(self) -> frozenset[str]:
        """The fields its maker named, by keyword or position, whatever their value: a resume refuses a value given
        even where it is the default (seeds=(0,) of a run of seeds 0 and 1). A copy made with every field given
        (dataclasses.replace) names those that differ from the defaults."""
        named = getattr(self, "_named", None)
        return named if named is not None else frozenset(n for n in _FIELDS if getattr(self, n) != getattr(DEFAULTS, n))


_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig))
_generated_init = TrainConfig.__init__


@functools.wraps(_generated_init)
def _noting_init(self: TrainConfig, *args, **kwargs) -> None:
    _generated_init(self, *args, **kwargs)
    given = frozenset(_FIELDS[:len(args)]) | frozenset(kwargs)
    self._named = given if len(given) < len(_FIELDS) else None  # type: ignore[attr-defined]  # None: a copy


DEFAULTS = TrainConfig()  # every option's default, one instance for what compares with them
TrainConfig.__init__ = _noting_init  # type: ignore[method-assign]

# What a resume may change (recorded with the step it changed at: config.json's "resumes", trainer/run.py), and where
# its own inputs are now (`penalties`, `dataset`: the same files moved, checked by sha256 and fingerprint, so nothing it
# computes changes; recorded as where they are); every other option is the run's own, from its config.json, and giving
# one with a resume is refused.
RESUME_OPTIONS = ("device", "threads", "progress", "penalties", "dataset")
SETTING_FLAGS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name in SETTING_NAMES)  # --steps, --lambda-base, ...
