"""``clutchd fleet``: many vehicles' logs replayed on a Dask cluster, one report of their clutches.

One job per module (dependencies point down the list):

    cli.py      the command: arguments, the cluster (LocalCluster or --scheduler), the summary line
    run.py      one Dask task per vehicle, results gathered and written once by the client
    report.py   the Parquet datasets (per engagement, per log), fleet-report.md and its PNGs
    rules.py    the rules that flag a vehicle, as validated configuration; their verdicts
    source.py   a manifest or a folder of VEHICLE/*.log, local or any fsspec URL, validated
    chain.py    one vehicle's logs in order through ``replay.replay_log`` (the task, pure)

Needs the ``fleet`` extra (dask[distributed], pyarrow, fsspec); nothing here is
imported by the daemon.
"""
