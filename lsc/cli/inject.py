"""`lsc inject run OUT_DIR` / `lsc inject report DB`: fault-injection campaigns on the compiled
binary (lsc.inject; docs/faults.md). Parse, call the library, print."""

from __future__ import annotations

from pathlib import Path

import click

from lsc.cli._core import _emit_json, _progress, cli, quiet_option


@cli.group("inject")
def inject_group() -> None:
    """Fault-injection campaigns on a compiled binary, recorded in a SQLite database."""


@inject_group.command("run")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--db", "db_path", type=click.Path(path_type=Path), default=None,
              help="Campaign database (default: OUT_DIR/inject.db).")
@click.option("--resume", is_flag=True, help="Continue the campaign in --db (same binary and settings).")
@click.option("-n", "n", type=int, default=None, help="Faults per stratum (instead of --margin).")
@click.option("--margin", type=float, default=None,
              help="Error margin per stratum; Leveugle et al. (DATE 2009) sample size (default 0.05).")
@click.option("--confidence", type=float, default=0.95, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--strata", default="storage", show_default=True,
              help="uniform, or a comma list of storage, layer, bit.")
@click.option("--storages", default=None, metavar="LIST",
              help="Storages to inject into (default: all of the binary's).")
@click.option("--fault-model", default="seu", show_default=True, help="seu | mbu2 (adjacent double bit).")
@click.option("--frames", type=int, default=2, show_default=True,
              help="Held-out synthetic lunar scenes the faults are spread over.")
@click.option("--snapshots", type=int, default=24, show_default=True,
              help="Golden snapshots per frame at layer boundaries.")
@click.option("--box-iou", type=float, default=0.5, show_default=True,
              help="A detection matches at box IoU >= this.")
@click.option("--mask-tol", type=float, default=0.1, show_default=True,
              help="Tolerated mask IoU drop of a matched detection.")
@click.option("--conf", type=float, default=0.25, show_default=True, help="Detection score threshold.")
@click.option("--due-cycles", type=float, default=2.0, show_default=True,
              help="A run longer than this many golden frames is a DUE.")
@click.option("--mitigations", default=None, metavar="LIST",
              help="Run with mitigations in place (docs/mitigations.md).")
@click.option("--tmr-ranking", "tmr_ranking", default=None, metavar="DB|criticality",
              help="tmr's layer ranking: an unmitigated campaign database of the same binary, or "
                   "`criticality` (lsc criticality's; default: OUT_DIR/inject.db).")
@click.option("--workers", type=int, default=1, show_default=True)
@click.option("--executor", default="local", show_default=True, help="local | ray")
@click.option("--address", default=None, help="Ray cluster: auto | ray://HOST:PORT (default: a local Ray).")
@click.option("--json", "as_json", is_flag=True, help="Print the campaign summary as JSON.")
@quiet_option
def inject_run_cmd(out_dir, db_path, resume, n, margin, confidence, seed, strata, storages, fault_model,
                   frames, snapshots, box_iou, mask_tol, conf, due_cycles, mitigations, tmr_ranking, workers,
                   executor, address, as_json):
    """Inject upsets into the binary in OUT_DIR and classify each against the golden run."""
    from lsc import api

    result = api.inject(
        out_dir, db=db_path, resume=resume, n=n, margin=margin, confidence=confidence, seed=seed,
        strata=strata, storages=storages, fault_model=fault_model, frames=frames,
        snapshots=snapshots, box_iou=box_iou, mask_tol=mask_tol, conf=conf, due_cycles=due_cycles,
        mitigations=mitigations, workers=workers, executor=executor, address=address, tmr_ranking=tmr_ranking,
        log=None if as_json else (lambda msg: click.echo(msg, err=True)),
        progress=_progress().enabled and not as_json)
    if as_json:
        _emit_json(dict(result.summary))
    else:
        click.echo(result.format())


@inject_group.command("report")
@click.argument("db_path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the tables as JSON.")
@click.option("--plot", "plot_dir", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="Draw the storage × bit heat map and per-layer bars into DIR (needs matplotlib, "
                   "the `eval` extra).")
@click.option("--criticality", "crit_dir", type=click.Path(path_type=Path), default=None, metavar="OUT_DIR",
              help="Compare the measured per-layer critical-SDC exposure with `lsc criticality`'s "
                   "ranking of OUT_DIR (the campaign's binary): Spearman's rho.")
def inject_report_cmd(db_path, as_json, plot_dir, crit_dir):
    """Outcome tables of a campaign database, with intervals."""
    from lsc import api

    result = api.inject_report(db_path, criticality=crit_dir, plot=plot_dir)
    if as_json:
        _emit_json(dict(result.summary))
    else:
        click.echo(result.format())
        for p in result.plots:
            click.echo(f"wrote {p}")
