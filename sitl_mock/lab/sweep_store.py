"""A sweep's results: one row per attempt in one file, Parquet (with pyarrow) or CSV, by its suffix.

Rows are added as attempts finish. A CSV file gets each row appended and
flushed at once; a Parquet file cannot be appended to, so it is rewritten
whole (to a temporary file, then renamed over the old one) at most every
`flush_s` seconds and when the sweep stops, so an interrupted sweep loses at
most the last few seconds of rows, never the file. Reopening the file
resumes: `attempts()` are the attempts already in it, which a rerun skips.
A file holding another sweep's rows is refused.
"""
from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

from sitl_mock.lab.sweep import CONDITIONS, SweepError, installed

# (name, type) of every column, in file order; None is a missing value (no touchdown, say).
COLUMNS: tuple[tuple[str, type], ...] = (
    ("sweep_id", str), ("sweep_file", str), ("attempt", int), ("seed", int),
    *((c.name, c.kind) for c in CONDITIONS),
    ("outcome", str), ("detail", str), ("touchdown_error_m", float), ("mae_x_m", float), ("mae_y_m", float),
    ("max_abs_x_m", float), ("max_abs_y_m", float), ("relocalizations", int), ("sim_time_s", float),
    ("wall_time_s", float),
)
COLUMN_NAMES = tuple(name for name, _ in COLUMNS)
WALL_TIME_COLUMNS = ("wall_time_s",)
FORMATS = (".parquet", ".csv")


def pyarrow_available() -> bool:
    return installed("pyarrow")


def default_results_path(sweep_source: str) -> Path:
    """sweep-NAME.parquet if pyarrow is installed, else sweep-NAME.csv."""
    return Path(f"sweep-{Path(sweep_source).stem}" + (".parquet" if pyarrow_available() else ".csv"))


def read_rows(path: Path) -> list[dict]:
    """The rows of a results file, typed by COLUMNS; raises SweepError if it is not one."""
    path = Path(path)
    if path.suffix == ".parquet":
        rows = _read_parquet(path)
    elif path.suffix == ".csv":
        rows = _read_csv(path)
    else:
        raise SweepError(f"{path}: results files end in {' or '.join(FORMATS)}")
    return rows


class ResultStore:
    def __init__(self, path: Path | str, sweep_id: str, flush_s: float = 5.0):
        self.path = Path(path)
        if self.path.suffix not in FORMATS:
            raise SweepError(f"{self.path}: results files end in {' or '.join(FORMATS)}")
        if self.path.suffix == ".parquet" and not pyarrow_available():
            raise SweepError(f"{self.path}: Parquet needs pyarrow (pip install -e '.[scale]'); or give a .csv file")
        self.sweep_id = sweep_id
        self.flush_s = flush_s
        self.rows = read_rows(self.path) if self.path.exists() else []
        others = {r["sweep_id"] for r in self.rows} - {sweep_id}
        if others:
            raise SweepError(f"{self.path}: holds rows of another sweep (id {sorted(others)[0]}, this one is "
                             f"{sweep_id}); give another results file")
        self._done = {r["attempt"] for r in self.rows}
        self._dirty = False
        self._last_flush = time.monotonic()
        if self.path.suffix == ".csv":
            self._rewrite_csv()          # drops a torn last line of an interrupted run; writes the header

    def attempts(self) -> set[int]:
        return self._done

    def append(self, row: dict) -> None:
        if row["attempt"] in self._done:
            raise ValueError(f"attempt {row['attempt']} is already in {self.path}")
        self.rows.append(row)
        self._done.add(row["attempt"])
        if self.path.suffix == ".csv":
            with open(self.path, "a", newline="") as f:
                csv.writer(f).writerow(_csv_values(row))
        else:
            self._dirty = True
            if time.monotonic() - self._last_flush >= self.flush_s:
                self.flush()

    def flush(self) -> None:
        if self._dirty:
            _write_parquet(self.path, self.rows)
            self._dirty = False
        self._last_flush = time.monotonic()

    def _rewrite_csv(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(COLUMN_NAMES)
            writer.writerows(_csv_values(r) for r in self.rows)
        os.replace(tmp, self.path)


# -- CSV ------------------------------------------------------------------------------------------
def _csv_values(row: dict) -> list:
    out = []
    for name, _ in COLUMNS:
        value = row[name]
        out.append("" if value is None else repr(value) if isinstance(value, float) else value)
    return out


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        lines = list(csv.reader(f))
    if not lines:
        return []
    if tuple(lines[0]) != COLUMN_NAMES:
        raise SweepError(f"{path}: not a sweep results file of this version (its columns differ)")
    rows = []
    for number, values in enumerate(lines[1:], start=2):
        if len(values) != len(COLUMNS):
            if number == len(lines):          # the torn last line of an interrupted run: flown again
                break
            raise SweepError(f"{path}:{number}: {len(values)} fields, expected {len(COLUMNS)}")
        rows.append({name: _parse(kind, text) for (name, kind), text in zip(COLUMNS, values)})
    return rows


def _parse(kind: type, text: str):
    if text == "":
        return None if kind is not str else ""
    return kind(text)


# -- Parquet --------------------------------------------------------------------------------------
def _arrow_schema():
    import pyarrow as pa

    types = {str: pa.string(), int: pa.int64(), float: pa.float64()}
    return pa.schema([(name, types[kind]) for name, kind in COLUMNS])


def _write_parquet(path: Path, rows: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: r["attempt"])
    table = pa.table({name: [_nan_to_none(r[name]) for r in rows] for name in COLUMN_NAMES},
                     schema=_arrow_schema())
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _read_parquet(path: Path) -> list[dict]:
    if not pyarrow_available():
        raise SweepError(f"{path}: reading Parquet needs pyarrow (pip install -e '.[scale]')")
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:                     # pyarrow's errors are ArrowInvalid, OSError, ...
        raise SweepError(f"{path}: not a readable Parquet file: {exc}") from None
    if tuple(table.column_names) != COLUMN_NAMES:
        raise SweepError(f"{path}: not a sweep results file of this version (its columns differ)")
    return table.to_pylist()


def _nan_to_none(value):
    return None if isinstance(value, float) and math.isnan(value) else value
