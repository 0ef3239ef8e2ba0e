"""`geo-build`: a dataset in, a penalty table (+ its FAISS index) out, and a short summary."""
from __future__ import annotations

from pathlib import Path

import click

from geo_common.errors import cli_errors, console_script
from penalty_builder import build as B
from penalty_builder import knn


def _summary(result: B.BuildResult, table_path: Path) -> str:
    st, pa = result.stats, result.meta["params"]
    index = pa["index"] + (f" (nlist {pa['nlist']}, nprobe {pa['nprobe']})" if pa["index"] == "ivf" else " (exact)")
    q = st["penalty_quantiles"]
    seconds = "  ".join(f"{stage} {s:.2f}" for stage, s in result.timings.items())
    check = st.get("index_check")
    checked = ([f"  vs exact  {check['rows']:,} rows searched again exactly: Ũ the same on {100 * check['rows_exact']:.1f} %, "
                f"at most {check['knn_distance_excess_max']:.3g} above (τ {st['tau']:.4g}); P off by ≤ {check['penalty_error_max']:.3g} "
                f"(mean {check['penalty_error_mean']:.2g}; the approximation only raises P)"] if check else [])
    fit = ([f"  fitted on {st['fit_rows']}: {st['n_fit']:,} of {st['n']:,} rows (μ, σ, index, τ, σ_MAD); "
            "the others scored against them"] if "fit_rows" in st else [])
    return "\n".join([
        f"geo-build  {result.meta['dataset']}   N = {st['n']:,}   φ dim {result.meta['embedding']['dim']}",
        f"  k {pa['k']}   alpha {pa['alpha']:g}   lambda_base {pa['lambda_base']:g}   index {index}",
        *fit,
        f"  tau {st['tau']:.4g}   sigma_MAD {st['sigma_mad']:.4g}   (rule: {st['standardisation']})",
        f"  penalised {100 * st['fraction_penalised']:.1f} % of {'split-0 ' if fit else ''}transitions",
        f"  penalty   p50 {q['0.5']:.4g}   p90 {q['0.9']:.4g}   p99 {q['0.99']:.4g}   max {q['1']:.4g}",
        *checked,
        f"  seconds   {seconds}",
        f"  wrote     {table_path}",
        f"            {B.index_path_for(table_path)}",
    ])


@click.command(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="geo-pessimism", prog_name="geo-build")  # importlib.metadata's version
@click.option("--dataset", required=True, metavar="NAME|PATH",
              help="A registered dataset name (`geo-data list`) or a file: D4RL-layout .hdf5/.h5, or a MIMIC cohort .csv.")
@click.option("--k", type=int, default=B.DEFAULT_K, show_default=True, help="Neighbours averaged in Ũ (the point itself excluded).")
@click.option("--alpha", type=float, default=B.DEFAULT_ALPHA, show_default=True,
              help="Quantile of Ũ taken as the safe threshold τ; the closest alpha share of the data gets no penalty.")
@click.option("--lambda-base", type=float, default=B.DEFAULT_LAMBDA_BASE, show_default=True,
              help="Base penalty scale λ_base, in reward units; the default suits rewards of order 1 per step.")
@click.option("--epsilon", type=float, default=B.DEFAULT_EPSILON, show_default=True, help="ε added to σ_MAD.")
@click.option("--index", type=click.Choice(knn.INDEX_KINDS), default="auto", show_default=True,
              help=f"kNN index: flat (exact), ivf (approximate, fast), auto (ivf from {knn.AUTO_IVF_MIN_N:,} transitions).")
@click.option("--nlist", type=int, default=None, show_default=True,
              help=f"IVF cells; default {knn.IVF_CELLS_PER_SQRT_N:g}·sqrt(N).")
@click.option("--nprobe", type=int, default=None, show_default=True, help=f"IVF cells searched per query; default {knn.IVF_NPROBE}.")
@click.option("--out", type=str, default=None, metavar="PATH", show_default=True,
              help="Table path or folder (default artifacts/<dataset>-k<k>-a<alpha>.parquet); the index goes beside it: x.parquet → x.faiss, another name → name + .faiss.")
@click.option("--quiet", is_flag=True, default=False, show_default=True,
              help="No progress bars or summary; print only the table's path.")
@cli_errors
def geo_build(dataset, k, alpha, lambda_base, epsilon, index, nlist, nprobe, out, quiet):
    """Build the Geo-IQL penalty table of a dataset: φ(s,a) → kNN → τ, σ_MAD → U, ρ, λ_adapt, P."""
    table_path, result = B.build_and_write(dataset, out, k=k, alpha=alpha, lambda_base=lambda_base, epsilon=epsilon,
                                           index=index, nlist=nlist, nprobe=nprobe, progress=not quiet)
    click.echo(table_path if quiet else _summary(result, table_path))


main = console_script(geo_build, "geo-build")  # the console entry point: its warnings one `warning:` line each


if __name__ == "__main__":
    main()
