"""``vpcalib study``: many players' measure -> calibrate -> sample -> table on a Dask cluster."""
from __future__ import annotations

from vpcalib.cli.args import EXIT_PARTIAL, input_file, int_range, output_dir
from vpcalib.core.errors import InputError
from vpcalib.study.spec import load_study


def add_parser(sub):
    p = sub.add_parser("study", help="run a study's players (stages as Dask tasks) into DIR",
                       description="Run every player of STUDY.json (data_schema/study.schema.json) through "
                                   "its stages (measure, calibrate, sample, table), each stage a Dask task: on "
                                   "a LocalCluster here (default) or on a running scheduler. A stage that "
                                   "fails is recorded and the rest goes on; a rerun skips the stages whose "
                                   "inputs and settings did not change and resumes interrupted samplers. "
                                   "Writes DIR/<player>/... and DIR/study_summary.json "
                                   "(data_schema/study_summary.schema.json; `vpcalib report --study` draws it).")
    p.add_argument("study", metavar="STUDY.json", type=input_file(), help="the study file")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder (on a disk every worker sees)")
    p.add_argument("--scheduler", default="local",
                   help="'local' (a LocalCluster on this machine, default) or tcp://HOST:PORT of a running "
                        "Dask scheduler")
    p.add_argument("--workers", type=int_range(1, 1024), default=None,
                   help="with --scheduler local: worker processes (default: one per core)")
    p.add_argument("--jax-cache", default=None,
                   help="compile cache: local, the folder (default $VPCALIB_JAX_CACHE); remote, a folder all "
                        "workers see, one sub-folder per CPU type")
    p.add_argument("--no-pin", action="store_true", help="do not bind each local worker to one core")
    p.add_argument("--quiet", action="store_true", help="no progress table")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import sys

    from vpcalib.study.cluster import dashboard_line, start_client  # lazy: loads dask.distributed
    from vpcalib.study.progress import ProgressTable  # lazy: with the cluster
    from vpcalib.study.run import run_study  # lazy: with the cluster

    if args.workers is not None and args.workers < 1:
        raise InputError("must be >= 1", field="--workers")
    if args.scheduler != "local" and not args.scheduler.startswith(("tcp://", "tls://", "ucx://", "inproc://")):
        raise InputError(f"{args.scheduler!r} is not a scheduler address", field="--scheduler",
                         fix="give 'local' or tcp://HOST:PORT")
    if args.scheduler != "local" and args.workers is not None:
        raise InputError("--workers is for --scheduler local", field="--workers",
                         fix="a remote cluster's workers are started by its scheduler's owner")
    study = load_study(args.study)      # every check before a worker starts
    client, cluster = start_client(args.scheduler, args.workers, jax_cache=args.jax_cache, pin=not args.no_pin)
    try:
        n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        print(f"{len(study.players)} players x {len(study.stages)} stages on {n} workers "
              f"({'LocalCluster' if cluster is not None else args.scheduler})", file=sys.stderr)
        print(dashboard_line(client), file=sys.stderr)
        table = ProgressTable(study, enabled=not args.quiet)
        try:
            res = run_study(study, args.out, client, on_update=table.update, on_start=table.started,
                            scheduler=args.scheduler)
        finally:
            table.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    s = res.summary
    for p in s["players"]:
        if p["status"] != "finished":
            bad = next(st for st in p["stages"] if st["status"] in ("failed", "blocked", "not run"))
            print(f"player {p['name']}: {bad['name']} {bad['status']}: {bad['message']}")
    print(f"{s['n_finished']} of {s['n_players']} players finished in {s['wall_s']:.0f} s; "
          f"wrote {res.summary_path}")
    # partial (docs/cli.md): the summary is written and lists each player that did not finish
    return 0 if s["n_finished"] == s["n_players"] else EXIT_PARTIAL
