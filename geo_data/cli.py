"""`geo-data`: list the known datasets, fetch D4RL files, regenerate medium-replay locally, inspect a dataset."""
from __future__ import annotations

import sys
import warnings

import click
import numpy as np

from geo_common.errors import UserError, cli_errors, console_script
from geo_data import generate as gen
from geo_data.d4rl import size_text

CONTEXT = {"help_option_names": ["-h", "--help"], "show_default": True}


def _text(value) -> str:
    """An HDF5 metadata value as text (h5py gives strings back as bytes)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (float, np.floating)):
        return f"{value:.6g}"
    return str(value)


@click.group(context_settings=CONTEXT)
@click.version_option(package_name="geo-pessimism", prog_name="geo-data")  # importlib.metadata's version
def main() -> None:
    """Datasets for the Geo-IQL toolkit: D4RL files, ICU-Sepsis, Minari, and local regenerations of D4RL medium-replay."""


@main.command("list")
@cli_errors
def list_() -> None:
    """Every known dataset name: its source, whether it is present locally (path, size; committed: in the store's
    manifest.json, the data committed results trained on), downloadable, generatable."""
    from geo_data.manifest import committed
    from geo_data.registry import known

    rows = [("NAME", "SOURCE", "LOCAL", "DOWNLOADABLE", "GENERATABLE")]
    for name, info in sorted(known().items()):
        path = info.locate()
        if path is not None:
            cut = info.source == "generated" and not gen.complete(path)  # --max-steps cut it short: not the rule's dataset
            local = (f"{path} ({size_text(path.stat().st_size)}{', committed' if committed(path) else ''}"
                     f"{', UNFINISHED: cut short by --max-steps; geo-data generate with a larger --max-steps continues it' if cut else ''})")
        else:  # a regeneration under way, or killed (rerunning it continues), says how far it got
            progress = gen.unfinished(name) if info.source == "generated" else None
            local = f"- (unfinished: {progress})" if progress else "-"
        rows.append((name, info.source, local, "yes" if info.downloadable else "no", "yes" if info.generatable else "no"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    for row in rows:
        click.echo("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) + "  " + row[-1])


@main.command()
@click.argument("name")
@click.option("--timeout", type=float, default=3600.0, metavar="SECONDS",
              help="Give up when the whole download (connection included) takes longer than this.")
@click.option("--stall-timeout", type=float, default=60.0, metavar="SECONDS",
              help="Give up when no byte arrives for this long (connecting or mid-transfer).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar (bytes, rate, ETA).")
@cli_errors
def fetch(name: str, timeout: float, stall_timeout: float, progress: bool) -> None:
    """Download the D4RL file NAME (e.g. hopper-medium-replay-v2) into the local store."""
    from geo_data import d4rl

    try:
        path = d4rl.download(name, timeout=timeout, stall_timeout=stall_timeout, progress=progress)
    except OSError as exc:  # network errors (urllib's URLError is an OSError) and disk errors
        raise UserError(f"could not download {name}: {exc}") from None
    click.echo(f"{name}: {path}")


@main.command("generate")
@click.argument("task")
@click.option("--seed", type=int, default=0, help="Seed of SAC, the env and the replay sampling.")
@click.option("--rule", type=click.Choice(tuple(gen.RULES)), default="medium", help="Where SAC stops: medium, at the first "
              "evaluation reaching --target-score (D4RL's stated protocol; registers as TASK-gen); d4rl-size, after D4RL's "
              f"number of transitions ({', '.join(f'{k} {v:,}' for k, v in gen.D4RL_SIZES.items())}) whatever the score "
              "(registers as TASK-d4rlsize-gen).")
@click.option("--max-steps", type=int, help=f"Stop after this many env steps even if the rule's stop is not reached (default: "
              f"{gen.DEFAULT_MAX_STEPS:,}; d4rl-size: D4RL's size). A rerun with a larger cap continues.")
@click.option("--target-score", type=float, help="medium: stop at the first evaluation whose mean D4RL-normalised score reaches this "
              f"(default: the medium level, {', '.join(f'{k} {v}' for k, v in gen.MEDIUM_SCORE.items())}).")
@click.option("--eval-every", type=int, default=5000, help="Evaluate the deterministic policy every N env steps.")
@click.option("--eval-episodes", type=int, default=5, help="Episodes per evaluation.")
@click.option("--learning-starts", type=int, default=1000, help="Uniform-random warm-up steps before SAC's first update.")
@click.option("--buffer-size", type=int, default=1_000_000, help="SAC's replay capacity (D4RL: 1M, i.e. every step kept).")
@click.option("--out", type=click.Path(dir_okay=False), help="Output HDF5 (default: the store's <task>-gen.hdf5, or <task>-d4rlsize-gen.hdf5 with --rule d4rl-size); its checkpoint sits beside it.")
@click.option("--resume/--no-resume", default=True, help="Continue from the checkpoint beside --out if there is one (a finished file is kept).")
@click.option("--threads", type=int, default=1, help="torch CPU threads (1 is fastest per core for 256-wide nets; results are reproducible per thread count).")
@click.option("--checkpoint-every", type=float, default=300.0, help=f"Seconds between checkpoints (SIGINT/SIGTERM also write one, within {gen.STOP_CHECK_STEPS} SAC steps, then stop).")
@click.option("--progress/--no-progress", default=True, help="Show a progress bar (steps, recent return, score, ETA to --max-steps).")
@cli_errors
def generate_(task: str, checkpoint_every: float, **options) -> None:
    """Regenerate D4RL's TASK (hopper-medium-replay, walker2d-medium-replay, halfcheetah-medium-replay) locally:
    SAC from scratch on the Gymnasium MuJoCo v5 env, every step recorded, D4RL's HDF5 layout.

    The file registers as TASK-gen (--rule d4rl-size: TASK-d4rlsize-gen): a faithful regeneration, not D4RL's own
    file. Rerunning the same command continues a killed run.
    """
    try:
        path = gen.generate(task, checkpoint_every_s=checkpoint_every, **options)
    except gen.GenerationInterrupted as stop:  # SIGINT, answered with a checkpoint
        click.echo(f"\n{stop}", err=True)
        sys.exit(130)
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the loop began
        click.echo("\ninterrupted: rerun the same command to continue from the last checkpoint", err=True)
        sys.exit(130)
    _print_summary(path)


@main.command()
@click.argument("datasets", nargs=-1, required=True)
@click.option("--steps", help="Comma-separated prefix lengths: also the shape of each dataset's first N steps "
              "(the buffer a generator stopped at N would have recorded).")
@click.option("--no-d4rl", is_flag=True, help="Leave out the rows of D4RL's known facts.")
@cli_errors
def shape(datasets: tuple[str, ...], steps: str | None, no_d4rl: bool) -> None:
    """A markdown table of each DATASET's shape (transitions, episodes, time-limit ends, episode return mean /
    median / p90 / max, best normalised episode) beside D4RL's medium-replay facts for its task."""
    from geo_data.registry import load_dataset
    from geo_data.scores import task_family
    from geo_data.shape import D4RL, markdown, shape as shape_of

    try:
        prefixes = [int(n) for n in steps.split(",")] if steps else []
    except ValueError:
        raise UserError(f"--steps {steps!r}: expected comma-separated step counts, e.g. 150000,250000") from None
    if any(n < 1 for n in prefixes):
        raise UserError(f"--steps {steps!r}: step counts must be positive")
    prefixes = list(dict.fromkeys(prefixes))  # one row each
    rows, families = [], []
    for name in datasets:
        data = load_dataset(name)
        if beyond := [n for n in prefixes if n >= len(data)]:  # its full buffer's row is the one above
            warnings.warn(f"--steps {', '.join(f'{n:,}' for n in beyond)}: {data.name} has {len(data):,} transitions; "
                          "no prefix row for that", stacklevel=2)
        rows += [shape_of(data)] + [shape_of(data, n) for n in prefixes if n < len(data)]
        family = task_family(data.name) or task_family(data.env_id)
        if family in D4RL and family not in families:
            families.append(family)
    click.echo(markdown(rows + ([] if no_d4rl else [D4RL[f] for f in families])))


@main.command()
@click.argument("dataset")
@click.option("--made-by", required=True, help="The command that made the file, for its manifest entry "
              "(e.g. 'geo-data generate hopper-medium-replay --rule d4rl-size').")
@cli_errors
def publish(dataset: str, made_by: str) -> None:
    """Put a regenerated DATASET (a name or a path) in the committed form: compressed, without the simulator
    states infos/qpos and infos/qvel, its sha256 in the store's manifest.json, checked on every load."""
    from geo_data.manifest import publish as publish_file
    from geo_data.registry import known

    info = known().get(dataset)
    path = info.locate() if info is not None else None
    record = publish_file(path or dataset, made_by)
    click.echo(f"{record['name']}: {record['transitions']:,} transitions, {size_text(record['bytes'])}, sha256 {record['sha256']}")


@main.command()
@click.argument("dataset")
@click.option("--penalties", required=True, type=click.Path(dir_okay=False), metavar="TABLE",
              help="The penalty table (geo-build's .parquet) whose P is subtracted; it must be this DATASET's (fingerprint).")
@click.option("--lambda-base", type=float, required=True, help="Rescale the table's P to this λ_base, P·λ/λ_table, "
              "as geo-train's --lambda-base does. Required: geo-train's own default is its task file's [geo-iql] "
              "lambda_base, not the table's (hopper's 0.3 on a table built at 0.1); `geo-train --penalties TABLE "
              "--print-config` shows it.")
@click.option("--format", "format_", type=click.Choice(("d4rl", "minari")), default="d4rl",
              help="d4rl: one HDF5 file in D4RL's layout (continuous actions only: a discrete dataset, e.g. "
                   "icu-sepsis-v2, needs minari); minari: a Minari dataset folder named by its id (needs the minari extra).")
@click.option("--out", required=True, type=click.Path(), help="The copy to write: a new path, or a copy an earlier "
              "export wrote (nothing else is replaced).")
@cli_errors
def export(dataset: str, penalties: str, lambda_base: float, format_: str, out: str) -> None:
    """Write a copy of DATASET (a name or a path) whose rewards are r − P, for another offline-RL library.

    Rewards r − P in float32 (no reward scale c; the raw returns' range is in the metadata for a library's
    reward scaler), the raw rewards in infos/raw_rewards, P in infos/penalties; docs/other-libraries.md.
    """
    from geo_data.export import penalised_copy, read_provenance

    found = read_provenance(penalised_copy(dataset, penalties, out, lambda_base=lambda_base, format=format_))
    click.echo(f"{out}: {found['geo.dataset']}, rewards r - P at lambda_base {found['geo.lambda_base']:g} (the table's "
               f"{found['geo.params']['lambda_base']:g}); raw episode returns {found['geo.raw_return_min']:.6g} to "
               f"{found['geo.raw_return_max']:.6g} (metadata geo.raw_return_min/max, for a reward scaler)")


def _print_summary(path) -> None:
    import h5py

    with h5py.File(path, "r") as f:
        meta = {key: f["metadata"][key][()] for key in ("steps", "stop_score", "reached_target", "target_score", "wall_time_s")}
        episodes = int(np.sum(f["terminals"][:] | f["timeouts"][:]))
    if np.isinf(meta["target_score"]):  # the d4rl-size rule
        stop = f"D4RL's size {'reached' if gen.complete(path) else 'NOT reached (capped by --max-steps)'}"
    else:
        stop = f"target {meta['target_score']:g}, {'reached' if meta['reached_target'] else 'NOT reached'}"
    click.echo(f"{path}: {meta['steps']} transitions, {episodes} episodes, stopping score {meta['stop_score']:.1f} "
               f"({stop}), wall time {meta['wall_time_s'] / 60:.1f} min")


@main.command()
@click.argument("dataset")
@click.option("--plot", type=click.Path(dir_okay=False), help="Also write a figure (.png, .pdf or .svg): each episode's normalised score (else return) "
              "by where it starts, their histogram, and a regeneration's evaluation curve.")
@cli_errors
def info(dataset: str, plot: str | None) -> None:
    """Transitions, episodes, return and normalised-score quantiles of DATASET (a name or a path)."""
    from geo_data.registry import load_dataset
    from geo_data.scores import normalized_score, task_family

    if plot:
        from geo_common.atomic import check_writable

        check_writable(plot, "no figure written")  # before loading the dataset
    data = load_dataset(dataset)
    if plot:
        from geo_common.atomic import refuse_input

        from geo_common.figures import figure_format

        refuse_input(plot, [data.source], "--plot")  # the figure never replaces the dataset
        figure_format(plot, "--plot")  # a known suffix, and no file of someone else's replaced
    scores = None
    returns = data.episode_returns()
    lengths = np.array([s.stop - s.start for s in data.episode_slices()])
    qs = (0, 25, 50, 75, 100)
    click.echo(f"dataset: {data.name} ({data.where})")
    if data.penalised_copy:  # its returns are of r − P: never read as the dataset's own
        click.echo(f"penalised copy (geo-data export) of {_text(data.metadata.get('geo.dataset'))} at λ_base "
                   f"{_text(data.metadata.get('geo.lambda_base'))}: the returns and scores below are of r − P")
    click.echo(f"transitions: {len(data)}  episodes: {len(returns)}  terminals: {int(data.terminals.sum())}  "
               f"obs dim: {data.obs_dim}  action dim: {data.action_dim}")
    click.echo("episode length  min/25/50/75/max: " + " / ".join(f"{v:.0f}" for v in np.percentile(lengths, qs)))
    click.echo("return          min/25/50/75/max: " + " / ".join(f"{v:.1f}" for v in np.percentile(returns, qs))
               + f"  mean {returns.mean():.1f}")
    family = task_family(data.name) or task_family(data.env_id)
    if family is not None:
        scores = normalized_score(family, returns)
        click.echo("normalised      min/25/50/75/max: " + " / ".join(f"{v:.1f}" for v in np.percentile(scores, qs))
                   + f"  mean {scores.mean():.1f}")
    for key in ("generated_locally", "algorithm", "env_id", "seed", "rule", "stop_score", "reached_target", "complete", "steps",
                "wall_time_s", "generated_on", "note"):
        if key in data.metadata:
            click.echo(f"{key}: {_text(data.metadata[key])}")
    if plot:
        from geo_data.figures import dataset_figure

        click.echo(f"figure: {dataset_figure(data, plot, scores)}")


entry = console_script(main, "geo-data")  # the console entry point: click's usage errors are one `error:` line too
