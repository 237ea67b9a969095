"""``clutchd replay``: CAN logs -> the live code path on the log's own timeline -> CSV + summary.

The package, one job per module (each module's docstring has the details):

    timeline.py   the replay core: a log's frames on their own timeline -> Pipeline
                  ticks -> CSV rows; the log's applied target pressure (open loop)
    csvsink.py    the CSV: columns, units, a tick's row, formatting and writing
    stages.py     one log file into its outputs, in this process or in stages beside
                  helper processes (reading + parser, CSV formatting)
    batch.py      the frontend over numpy arrays (the default for files): a chunk of
                  frames decoded, E2E-checked and sampled at the ticks at once, the
                  same ticks and state as Replayer.feed
    summary.py    what one log's replay reports: its result, the inputs it lacked,
                  a few lines on stdout, the plot
    cli.py        the ``clutchd replay`` command: arguments, several logs as one
                  vehicle history or independent

Imports go one way: a module imports only modules after it in cli, stages,
batch, summary, timeline, csvsink. The names below are the package's interface
(``from clutchd import replay``); they are bound here once, so a test patches a
name in the module that uses it (``replay.stages.idle_cores``), not here.
"""

from clutchd.replay.cli import EXIT_INTERRUPTED, EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, add_subparser, out_names, run
from clutchd.replay.csvsink import CSV_COLUMNS, CsvSink, format_rows
from clutchd.replay.stages import (PARALLEL_MIN_BYTES, TICKS_PER_BATCH, Options, Progress, idle_cores, replay_log,
                                   use_helpers)
from clutchd.replay.summary import LogResult, plot_csv, print_summary
from clutchd.replay.timeline import Replayer, Spans, applied_pressure_tap, replay_frames, used_keys

__all__ = [
    "CSV_COLUMNS", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_RUNTIME", "EXIT_USAGE", "PARALLEL_MIN_BYTES",
    "TICKS_PER_BATCH", "CsvSink", "LogResult", "Options", "Progress", "Replayer", "Spans", "add_subparser",
    "applied_pressure_tap", "format_rows", "idle_cores", "out_names", "plot_csv", "print_summary", "replay_frames",
    "replay_log", "run", "use_helpers", "used_keys",
]
