"""`geo-train`: train Geo-IQL (or IQL, BC, CQL) on a dataset and its penalty table, every seed at once.
`geo-export`: one seed's trained policy as a TorchScript or ONNX file (trainer/policy.py)."""
from __future__ import annotations

import sys

import click

from geo_common.errors import UserError, cli_errors, console_script
from geo_common.seeds import seeds_option
from geo_common.threads import threads_option
from trainer.algos import NAMES
from trainer.loggers import LOGGERS
from trainer.options import FORMATS, REQUESTS, RESUME_OPTIONS, TrainConfig

FROM_TASK = "(default: trainer/configs/<task>.toml, else CORL's)"


def _loggers(ctx, param, value: str) -> tuple[str, ...]:
    names = [n.strip() for n in value.split(",") if n.strip()]
    if bad := [n for n in names if n not in LOGGERS]:
        raise click.BadParameter(f"{value!r}: unknown {', '.join(bad)} (expected a comma-separated list of {', '.join(LOGGERS)})")
    return tuple(dict.fromkeys(["csv", *names]))


@click.command(context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(package_name="geo-pessimism", prog_name="geo-train")  # importlib.metadata's version
@click.option("--penalties", type=click.Path(dir_okay=False), help="Penalty table from geo-build; its metadata names the dataset. With another --algo it only scores the policy's OOD distance. With --resume: where the run's own table is now, if it moved (its sha256 must be the one config.json recorded).")
@click.option("--dataset", help="Dataset name or path (default: the table's geo.dataset). With --resume: where the run's own dataset file is now, if it moved (its fingerprint must be the one config.json recorded).")
@click.option("--env", help="Evaluation env id, or 'none' to train without evaluation (default: the dataset file's metadata/env_id, e.g. Walker2d-v5 for a -gen regeneration; for D4RL's -v2 files the v4 env of the model they were collected on, e.g. Walker2d-v4; see docs/datasets.md).")
@click.option("--algo", type=click.Choice(NAMES), help="Algorithm (default: geo-iql with --penalties, else iql).")
@click.option("--steps", type=int, help="Gradient steps, every seed takes each (default: trainer/configs/<task>.toml's, else 1000000).")
@click.option("--seeds", default="0", callback=seeds_option, help="Comma-separated seeds, trained at once as a batched ensemble.")
@click.option("--seed", type=int, help="One seed: the same as --seeds N (the singular geo-export takes).")
@click.option("--eval-every", type=int, help="Evaluate every N steps and at the end (default: trainer/configs/<task>.toml's, else 5000).")
@click.option("--eval-episodes", type=int, default=TrainConfig.eval_episodes, help="Evaluation episodes per seed.")
@click.option("--eval-max-steps", type=int, help="Cap on evaluation episode length (default: the env's own limit).")
@click.option("--device", default=TrainConfig.device, help="auto (CUDA when present) | cpu | cuda[:i]. With --resume, auto is the "
              "run's own device kind; another device of that kind is warned about and recorded, another kind refused.")
@click.option("--out", type=click.Path(file_okay=False), help="Run directory (default: artifacts/runs/<dataset>/<algo>/<timestamp>/).")
@click.option("--resume", type=click.Path(file_okay=False), help="Continue this run directory where it stopped (its own config.json).")
@click.option("--scale-penalty/--no-scale-penalty", default=None, help="Where the reward scale c (normalize_reward) sits: r' = c·(r − P), the default, or r' = c·r − P, the paper's Algorithm 1 on CORL's normalised batches (1/c times stronger). Default: the task file's scale_penalty, else true; recorded in config.json's settings.")
@click.option("--lambda-base", type=float, help="Rescale the table's penalty to this λ_base, P·λ/λ_table (default: [geo-iql] lambda_base of trainer/configs/<task>.toml, else the table's own).")
@click.option("--batch-size", type=int, help=f"Batch size per seed {FROM_TASK}.")
@click.option("--checkpoint-every", type=int, default=TrainConfig.checkpoint_every, help="Write checkpoints/step_<N>.pt every N steps (and at the end).")
@click.option("--log-every", type=int, default=TrainConfig.log_every, help="Append training metrics to metrics.csv every N steps.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), help="A TOML file layered over trainer/configs/<task>.toml ([common], [iql], [geo-iql], [bc], [cql]).")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE", help="Override one setting or hyperparameter, layered last over trainer/configs/<task>.toml and --config; repeatable, VALUE a TOML value: --set iql.beta=5 --set common.batch_size=128 --set iql.hidden=[64,64].")
@click.option("--print-config", is_flag=True, help="Print the resolved settings and hyperparameters with the file or flag each came from, then exit without training.")
@click.option("--logger", default="csv", callback=_loggers, help="Comma-separated: csv (metrics.csv, always written), tensorboard (DIR/tensorboard/seed_<s>/, scalars and hyperparameters; pip install tensorboard, or '.[tensorboard]' from a checkout) and wandb (a W&B run per seed, grouped by the run directory, files under DIR/wandb/; $WANDB_PROJECT, default geo-pessimism; WANDB_MODE=offline works without a network; pip install wandb, or '.[wandb]').")
@click.option("--run-name", help="The default run directory's last component: artifacts/runs/<dataset>/<algo>/NAME/ instead of a timestamp.")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar (steps/s, ETA).")
@click.option("--threads", callback=threads_option, help="torch CPU threads: a count, or 'auto' for the cores no other process is using now (default: 1 on a CPU: it cannot be slowed by other processes, and parallel runs use the other cores). Results are exact per thread count; a resumed run keeps its own unless given.")
@click.option("--precision", type=click.Choice(REQUESTS), default=TrainConfig.precision, help="fp32; bf16: the matmuls between hidden layers on bfloat16 inputs with float32 accumulation, the input and output layers, weights, optimiser state and losses float32 — oneDNN's bf16 mode on float32 tensors on AMX-BF16 CPUs, bfloat16 tensors on AVX512-BF16 CPUs without AMX and on CUDA, fp32 (with a warning) where the CPU has no bf16 units; bf16-tensors: bfloat16 tensors on every machine (emulated, slower than fp32, without bf16 units); auto: bf16 where oneDNN's mode runs on bf16 units (AMX), else bf16 tensors on a CPU kind where they are validated against fp32 (docs/training.md), else fp32. config.json records what was computed; a resumed run keeps its own.")
@click.pass_context
@cli_errors
def main(ctx: click.Context, config_file, print_config, seed, **options) -> None:
    """Train Geo-IQL (IQL on r' = c·(r − P[I]) from a geo-build table), or IQL, BC or CQL, every seed at once.

    \b
    Examples:
      geo-train --penalties artifacts/hopper-medium-replay-v2-k10-a0.3.parquet --seeds 0,1,2,3,4
      geo-train --dataset hopper-medium-replay-v2 --algo cql --steps 100000
      geo-train --resume artifacts/runs/hopper-medium-replay-v2/geo-iql/20260101-120000
      geo-train --dataset hopper-medium-replay-v2 --set iql.beta=5 --run-name beta5 --print-config
    """
    if seed is not None:
        if ctx.get_parameter_source("seeds") == click.core.ParameterSource.COMMANDLINE:
            raise UserError("give --seed N (one seed) or --seeds A,B,... (one or more), not both")
        options["seeds"] = (seed,)
    if options["resume"]:
        given = [
            name for name in options
            if name not in ("resume", *RESUME_OPTIONS)
            and ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE
        ] + (["seed"] if seed is not None else [])  # fmt: skip
        if given or config_file:
            opts = {p.name: p.opts[0] for p in ctx.command.params}
            flags = ", ".join(dict.fromkeys(opts[n] for n in given + (["config_file"] if config_file else [])))
            raise UserError(f"--resume continues a run with its own config.json; drop {flags}")
    # torch loads here, after click has parsed (and answered --help) without it
    from trainer.loop import RunInterrupted, train
    from trainer.setup import describe_config

    # A resume's TrainConfig names only what a resume may change (every other flag was refused above).
    config = (TrainConfig(**{name: options[name] for name in ("resume", *RESUME_OPTIONS)}) if options["resume"]
              else TrainConfig(config=config_file, **options))
    if print_config:
        click.echo(describe_config(config))
        return
    try:
        run_dir = train(config)
    except RunInterrupted as stop:  # train() raises it for Python callers; the command's contract is 128 + signal
        print(f"\n{stop}", file=sys.stderr)
        sys.exit(128 + stop.signum)
    click.echo(summary_lines(run_dir))


def summary_lines(run_dir) -> str:
    """The run's headline numbers (mean ± std over seeds) and where its files are."""
    from trainer.run import RunDir

    summary = RunDir(run_dir).read_summary()
    head = f"{summary['algo']} on {summary['dataset']}: {summary['steps_done']:,} steps × {len(summary['seeds'])} seeds"
    rows = [f"  {name:<24} {m['mean']:.4f}" + (f" ± {m['std']:.4f}" if m["std"] is not None else "")
            for name, m in summary["metrics"].items()]
    return "\n".join([head, *rows, f"run: {run_dir}"])


@click.command(context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(package_name="geo-pessimism", prog_name="geo-export")
@click.argument("run", type=click.Path(file_okay=False))
@click.option("--seed", type=int, help="Which seed's policy (default: the run's only seed).")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="torchscript", help="Output format: torchscript (torch.jit.load), or onnx (onnxruntime; the onnx extra: pip install onnx onnxruntime). Either holds the seed's actor and the state normalisation only.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="File to write, e.g. policy.pt.")
@cli_errors
def export_main(run, seed, fmt, out) -> None:
    """Export one seed's policy of a geo-train run directory as a file that runs without this package.

    \b
    It holds that seed's actor and the run's state normalisation only, and maps raw observations [M, ds]
    (TorchScript: float32 or float64, or one observation [ds]; ONNX: float32, input "observations") to
    deterministic actions, [M, da] float32 (continuous) or [M] int64 indices (discrete):
      geo-export artifacts/runs/hopper-medium-replay-v2/geo-iql/20260101-120000 --seed 0 --out policy.pt
      python -c "import torch; print(torch.jit.load('policy.pt')(torch.zeros(1, 11)))"
      geo-export RUN --seed 0 --format onnx --out policy.onnx
    """
    import warnings

    from trainer.policy import export_policy

    with warnings.catch_warnings(record=True) as said:  # an unfinished or failed run, a bf16 one: one line each
        warnings.simplefilter("always", UserWarning)
        path = export_policy(run, seed, out, fmt)
    for warning in said:
        if issubclass(warning.category, UserWarning):
            click.echo(f"warning: {warning.message}", err=True)
        else:
            warnings.showwarning(warning.message, warning.category, warning.filename, warning.lineno)
    click.echo(f"{fmt}: {path}")


# Console entry points (pyproject.toml): click's usage errors are one `error:` line there too.
entry = console_script(main, "geo-train")
export_entry = console_script(export_main, "geo-export")
