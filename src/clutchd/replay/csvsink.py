"""The replay's CSV: its columns and units, one row per tick, formatted and written.

One row per tick, SI units + bar (``CSV_COLUMNS``, ``CSV_UNITS``). A value that
cannot be known is an empty field, never "nan": an input the log does not carry
(unmapped, never received, stale or invalid at that tick) and an estimate that
needs such an input (``OUTPUT_NEEDS``), e.g. the slip state without the motor
speed.
"""

from __future__ import annotations

import multiprocessing
import operator
import pickle
import signal
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from clutchd.bus.dbcmap import INPUTS
from clutchd.core.types import NAN, TickInputs, TickOutputs

ROWS_PER_WRITE = 4096

# (CSV column, TickOutputs attribute, unit); the first ones in the order issue 6 lists them
OUTPUT_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("est_clutch_torque", "est_clutch_torque_nm", "Nm"),
    ("est_eng_torque", "est_eng_torque_nm", "Nm"),
    ("slip_engaged", "slip_engaged", "0/1"),
    ("engagement", "engagement_count", "count"),
    ("slope_gain", "slope_gain", "1"),
    ("parallel_shift", "parallel_shift_bar", "bar"),
    ("torque_constant", "torque_constant", "1"),
    ("target_pressure", "target_pressure_bar", "bar"),
)
# after them: applied_pressure, ctrl_mode, inputs_valid, then these and the inputs
EXTRA_OUTPUT_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("target_current", "target_current_ma", "mA"),
    ("adapt_active", "adapt_active", "0/1"),
    ("periods", "period_count", "count"),
    # both clutch torque estimates, whichever est_clutch_torque is (control.observer.method)
    ("est_clutch_torque_paper", "est_clutch_torque_paper_nm", "Nm"),
    ("est_clutch_torque_fused", "est_clutch_torque_fused_nm", "Nm"),
)
# An estimate is empty at a tick where an input it is computed from is missing:
# the observers need w_e and T_e_nom (W8-W9; the fused one goes on without the motor side),
# the slip state needs w_e - w_m (W14).
OUTPUT_NEEDS: dict[str, tuple[str, ...]] = {
    "est_clutch_torque": ("eng_speed", "eng_torque_nom"),
    "est_clutch_torque_paper": ("eng_speed", "eng_torque_nom"),
    "est_clutch_torque_fused": ("eng_speed", "eng_torque_nom"),
    "est_eng_torque": ("eng_torque_nom",),
    "slip_engaged": ("eng_speed", "mot_speed"),
}
# never empty, always whole numbers (formatting them as such is faster)
INTEGER_COLUMNS = frozenset(("engagement", "ctrl_mode", "inputs_valid", "adapt_active", "periods",
                             "request_valid"))
_INPUT_UNITS = {"rad_s": "rad/s", "nm": "Nm", "bar": "bar", "mm": "mm", "degc": "degC", "ma": "mA"}


def _input_columns() -> tuple[tuple[str, str, str], ...]:
    """(logical input, TickInputs attribute, unit) of every input, in TickInputs order."""
    out = []
    for name, (attr, _) in INPUTS.items():
        suffix = attr[len(name) + 1:]
        out.append((name, attr, _INPUT_UNITS.get(suffix, "1")))
    return tuple(out)


INPUT_COLUMNS = _input_columns()
CSV_COLUMNS: tuple[str, ...] = (
    ("t",) + tuple(c for c, _, _ in OUTPUT_COLUMNS) + ("applied_pressure", "ctrl_mode", "inputs_valid")
    + tuple(c for c, _, _ in EXTRA_OUTPUT_COLUMNS) + ("request_valid",) + tuple(c for c, _, _ in INPUT_COLUMNS))
# t to the microsecond, whole numbers as such, the rest with 10 significant digits
ROW_FORMAT = "%.6f," + ",".join("%d" if c in INTEGER_COLUMNS else "%.10g" for c in CSV_COLUMNS[1:]) + "\n"
CSV_UNITS: dict[str, str] = {
    "t": "s", **{c: u for c, _, u in OUTPUT_COLUMNS}, "applied_pressure": "bar", "ctrl_mode": "0-3",
    "inputs_valid": "0/1", **{c: u for c, _, u in EXTRA_OUTPUT_COLUMNS}, "request_valid": "0/1",
    **{c: u for c, _, u in INPUT_COLUMNS}}


# One tick as the replay hands it over: its CSV_COLUMNS values in that order.
Row = tuple[float | int | bool, ...]


def _row_function() -> Callable[[float, TickOutputs, TickInputs, float], Row]:
    """``row(t_s, out, inp, applied_pressure_bar)``: a tick's CSV_COLUMNS values, generated
    from the column tables as one tuple of attribute reads (a third of the time of
    attrgetters and unpacking, once per tick); the source holds only attribute names of
    TickOutputs / TickInputs."""
    values = (["t_s"] + [f"out.{a}" for _, a, _ in OUTPUT_COLUMNS]
              + ["applied", "out.ctrl_mode", "inp.measurements_valid"]
              + [f"out.{a}" for _, a, _ in EXTRA_OUTPUT_COLUMNS] + ["inp.request_valid"]
              + [f"inp.{a}" for _, a, _ in INPUT_COLUMNS])
    assert len(values) == len(CSV_COLUMNS)
    namespace: dict[str, Any] = {}
    exec(compile(f"def row(t_s, out, inp, applied):\n    return ({', '.join(values)})\n", "<replay row>", "exec"),
         namespace)
    return namespace["row"]


csv_row = _row_function()


def _needs_indices() -> tuple[tuple[int, ...], tuple[tuple[int, tuple[int, ...]], ...]]:
    """Row indices: (every input some estimate needs, ((estimate, its inputs), ...))."""
    column = {name: i for i, name in enumerate(CSV_COLUMNS)}
    needs = tuple((column[o], tuple(column[i] for i in ins)) for o, ins in OUTPUT_NEEDS.items())
    return tuple(sorted({i for _, ins in needs for i in ins})), needs


_NEEDED, _NEEDS = _needs_indices()
# the first once more: itemgetter returns a tuple only for two or more (a repeat changes no NaN test)
_needed_values = operator.itemgetter(*_NEEDED, _NEEDED[0])


def format_rows(rows: Sequence[Row]) -> str:
    """CSV text of ``rows``: an estimate whose inputs are missing (OUTPUT_NEEDS) and every
    NaN become empty fields."""
    lines = []
    append = lines.append
    for row in rows:
        # NaN if a needed input is NaN (or if +inf meets -inf: the check then finds nothing)
        total = sum(_needed_values(row))
        if total != total:
            cells = list(row)
            for o, needed in _NEEDS:
                if any(row[i] != row[i] for i in needed):
                    cells[o] = NAN
            row = tuple(cells)
        append(ROW_FORMAT % row)
    return "".join(lines).replace("nan", "")


class CsvSink:
    """The CSV of one replay: one row per tick, formatted and written ROWS_PER_WRITE at a time.

    ``format_rows`` runs here or, with ``in_child``, in a second process that
    gets the rows pickled: formatting ~30 numbers per tick is a large share of
    what replay adds to the core, and on a long log it then runs beside the
    replay. Both ways write the same bytes.
    """

    def __init__(self, path: str | Path, in_child: bool = False) -> None:
        self._rows: list[Row] = []
        self._file: TextIO | None = None
        self._child = None
        header = ",".join(CSV_COLUMNS) + "\n"
        if in_child:
            context = multiprocessing.get_context(
                "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
            receiver, self._conn = context.Pipe(duplex=False)
            self._child = context.Process(target=_csv_child, args=(receiver, str(path), header), daemon=True)
            self._child.start()
            receiver.close()
        else:
            self._file = open(path, "w", newline="", encoding="ascii")  # noqa: SIM115 - closed in close()
            self._file.write(header)

    def add(self, row: Row) -> None:
        self._rows.append(row)
        if len(self._rows) >= ROWS_PER_WRITE:
            self.flush()

    def extend(self, rows: Sequence[Row]) -> None:
        """``add`` of each of ``rows``; the same bytes."""
        self._rows.extend(rows)
        if len(self._rows) >= ROWS_PER_WRITE:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        if self._child is not None:
            try:
                self._conn.send_bytes(pickle.dumps(self._rows, pickle.HIGHEST_PROTOCOL))
            except OSError as exc:     # BrokenPipeError: it could not write and stopped
                raise OSError(f"the CSV writing process stopped ({exc})") from None
        else:
            self._file.write(format_rows(self._rows))
        self._rows = []

    def close(self) -> None:
        self.flush()
        if self._child is not None:
            self._conn.send_bytes(b"")
            self._conn.close()
            self._child.join()
            if self._child.exitcode:
                raise OSError(f"the CSV writing process failed (exit code {self._child.exitcode})")
        else:
            self._file.close()


def _csv_child(receiver: Any, path: str, header: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's: it sends what it has
    with open(path, "w", newline="", encoding="ascii") as f:
        f.write(header)
        while True:
            try:
                rows = pickle.loads(receiver.recv_bytes())
            except (EOFError, OSError, pickle.UnpicklingError, ValueError):
                break   # the end (b"" does not unpickle), or a send cut short by Ctrl-C
            f.write(format_rows(rows))

