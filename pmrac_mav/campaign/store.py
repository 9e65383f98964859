"""The results of a campaign on disk: every finished flight at once, in a dataset a kill cannot corrupt.

Layout of a campaign directory::

    DIR/campaign.json          what was flown: spec path, spec text, identity hash, controllers
    DIR/results/*.parquet      the dataset: one row per flight (one file per finished chunk)
    DIR/journal/*.jsonl        flights finished since the last Parquet file (one JSON line each)
    DIR/corrupt/               files found unreadable (kept for inspection, not read)

Two layers.  The **journal** takes each flight the moment its worker finishes
it: the worker streams the row to the coordinating process (a queue of the
local pool; a Dask event), which appends it as one JSON line with one
``write`` system call (no user-space buffer), so a kill of any process at any
instant (SIGKILL included) loses only the flights still being flown.  The
**Parquet dataset** takes the rows of each finished chunk: written under a
hidden temporary name, flushed to disk (``fsync``) and renamed into place
(atomic on POSIX), so it only ever holds complete files; the journal is
``fsync``ed at the same moments.  A power failure can therefore lose at most
the journal lines written since the last finished chunk.  When a run ends
(or the next run starts after a kill) the journal's rows that are not in the
dataset yet are written as one more Parquet file and the journal is removed
(:func:`compact_journals`).  Readers (:func:`done_flights`,
:func:`read_results`, ``campaign report``, ``--resume``) see both layers, a
torn last journal line (a kill in the middle of a ``write``) is skipped.

A half-written temporary Parquet file is never read (it is deleted on the
next run).  A file that cannot be read anyway (damaged by something else) is
moved to ``DIR/corrupt/`` with a warning and its flights are flown again by
``--resume``; ``DIR/results`` stays a clean dataset for
``pyarrow.parquet.read_table``.  Rows whose flight raised an error carry the
message in ``error``; ``--resume`` flies those again too, and readers keep,
for each (draw, controller), the last good row.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
import uuid
from pathlib import Path

MANIFEST = "campaign.json"
RESULTS = "results"
JOURNAL = "journal"
CORRUPT = "corrupt"
FORMAT = 1


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - depends on the installed extras
        raise RuntimeError("campaigns need pyarrow: pip install 'pmrac-mav[campaign]'") from None
    return pa, pq


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_manifest(out: Path, spec) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / RESULTS).mkdir(exist_ok=True)
    data = {"format": FORMAT, "name": spec.name, "spec_path": str(spec.file) if spec.file else None,
            "identity": spec.identity, "controllers": list(spec.controllers), "draws_total": spec.n_draws,
            "seed": spec.seed, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "spec_text": spec.text}
    tmp = out / f".{MANIFEST}.{uuid.uuid4().hex[:8]}"
    tmp.write_text(json.dumps(data, indent=1), encoding="utf-8")
    os.replace(tmp, out / MANIFEST)
    _fsync_dir(out)


def read_manifest(out: Path) -> dict | None:
    p = Path(out) / MANIFEST
    if not p.is_file():
        return None
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
        if not isinstance(m, dict) or m.get("format") != FORMAT or "identity" not in m:
            raise ValueError("unknown format")
        return m
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not a campaign manifest ({exc})") from None


def write_chunk(out: Path, rows: list[dict]) -> Path:
    """Write one chunk's rows atomically; returns the file."""
    pa, pq = _pa()
    res = Path(out) / RESULTS
    first = min(r["draw"] for r in rows)
    tag = uuid.uuid4().hex[:8]
    final = res / f"chunk-{first:09d}-{tag}.parquet"
    tmp = res / f".tmp-{tag}.parquet"
    table = rows_table(rows)
    with open(tmp, "wb") as fh:
        pq.write_table(table, fh, compression="zstd")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    _fsync_dir(res)
    return final


_STRING = ("campaign", "identity", "controller", "vehicle", "scenario", "crash_reason", "error", "worker")
_INT = ("draw", "cell", "fault_rotor", "seed", "allocation_fallbacks", "rejected_inputs")
_BOOL = ("crashed", "success")
_LIST = ("pos_err_peak_ned_m", "lambda_true_final", "lambda_hat_final", "theta_d_pos_hat_final_n",
         "lambda_err_max_after_5s")
_JSON = ("step_response",)


def _column_type(pa, values, key=""):
    """Fixed types for the known columns (so every file has the same schema), inferred for others."""
    for keys, tp in ((_STRING, pa.string()), (_INT, pa.int64()), (_BOOL, pa.bool_()),
                     (_LIST, pa.list_(pa.float64())), (_JSON, None)):
        if key in keys:
            return tp
    kinds = {type(v) for v in values if v is not None}
    if not kinds:
        return pa.null()
    if kinds <= {bool}:
        return pa.bool_()
    if kinds <= {int}:
        return pa.int64()
    if kinds <= {int, float}:
        return pa.float64()
    if kinds <= {str}:
        return pa.string()
    if kinds <= {list, tuple}:
        return pa.list_(pa.float64())
    return None  # dicts and mixtures: stored as JSON text


def rows_table(rows: list[dict]):
    """A pyarrow table from flight rows (lists → list<double>, dicts → JSON text)."""
    pa, _ = _pa()
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    cols = {}
    for k in keys:
        vals = [r.get(k) for r in rows]
        tp = _column_type(pa, vals, k)
        if tp is None:
            cols[k] = pa.array([None if v is None else json.dumps(v) for v in vals], type=pa.string())
        elif tp == pa.list_(pa.float64()):
            cols[k] = pa.array([None if v is None else [float(x) for x in v] for v in vals], type=tp)
        else:
            cols[k] = pa.array(vals, type=tp)
    return pa.table(cols)


def clean_temporaries(out: Path) -> int:
    """Delete half-written files of an interrupted run; returns how many."""
    n = 0
    res = Path(out) / RESULTS
    if res.is_dir():
        for p in res.glob(".tmp-*"):
            try:
                p.unlink()
                n += 1
            except OSError:
                pass
    return n


def result_files(out: Path) -> list[Path]:
    res = Path(out) / RESULTS
    return sorted(p for p in res.glob("*.parquet") if not p.name.startswith(".")) if res.is_dir() else []


def _read_file(pq, f: Path, columns=None):
    try:
        return pq.read_table(f, columns=columns)
    except Exception as exc:  # pyarrow raises ArrowInvalid/OSError/… for damaged files
        bad = f.parent.parent / CORRUPT / f.name
        try:
            bad.parent.mkdir(exist_ok=True)
            os.replace(f, bad)
        except OSError:
            pass
        msg = " ".join(str(exc).split())[:120]
        print(f"pmrac-mav: warning: {f}: unreadable ({type(exc).__name__}: {msg}); moved to "
              f"{bad}, its flights will be flown again", file=sys.stderr)
        return None


def _parquet_done(out: Path) -> set[tuple[int, str]]:
    pa, pq = _pa()
    done: set[tuple[int, str]] = set()
    for f in result_files(out):
        t = _read_file(pq, f)
        if t is None:
            continue
        d = t.column("draw").to_pylist()
        c = t.column("controller").to_pylist()
        e = t.column("error").to_pylist() if "error" in t.column_names else [None] * len(d)
        done.update((int(a), b) for a, b, err in zip(d, c, e) if err is None)
    return done


def done_flights(out: Path) -> set[tuple[int, str]]:
    """(draw, controller) pairs that have a good row on disk (Parquet dataset or journal)."""
    done = _parquet_done(out)
    done.update((int(r["draw"]), r["controller"]) for r in journal_rows(out) if r.get("error") is None)
    return done


def read_results(out: Path):
    """All rows as one pyarrow table, one row per (draw, controller): the last good one.

    Includes the journal's rows (flights finished after the last Parquet file of a killed run).
    """
    pa, pq = _pa()
    tables = [t for t in (_read_file(pq, f) for f in result_files(out)) if t is not None and t.num_rows]
    pending = journal_rows(out)
    if pending:
        tables.append(rows_table(pending))
    if not tables:
        return None
    table = pa.concat_tables(tables, promote_options="permissive")
    draws = table.column("draw").to_pylist()
    ctrls = table.column("controller").to_pylist()
    errs = table.column("error").to_pylist() if "error" in table.column_names else [None] * len(draws)
    keep: dict[tuple[int, str], int] = {}
    for i, (d, c, e) in enumerate(zip(draws, ctrls, errs)):
        k = (d, c)
        if k not in keep or e is None or errs[keep[k]] is not None:
            keep[k] = i   # the last good row wins; an error row only replaces an error row
    idx = sorted(keep.values(), key=lambda i: (draws[i], ctrls[i]))
    return table.take(pa.array(idx, type=pa.int64()))


# --------------------------------------------------------------------------- the journal
def _json_default(v):
    item = getattr(v, "item", None)          # numpy scalars
    if callable(item):
        return item()
    tolist = getattr(v, "tolist", None)      # numpy arrays
    if callable(tolist):
        return tolist()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


class Journal:
    """Append-only JSON-lines file of finished flights (module docstring): one ``write`` per flight.

    :meth:`append` is thread-safe (rows arrive from a queue reader thread or the Dask client's
    event loop, and from the coordinator's main thread) and writes each (draw, controller) once.
    ``latency_s`` collects, for rows that carry ``finished_unix_s``, the time from the end of the
    flight in its worker to its line in this file.
    """

    def __init__(self, out: Path):
        d = Path(out) / JOURNAL
        d.mkdir(parents=True, exist_ok=True)
        self.path = d / f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{uuid.uuid4().hex[:8]}.jsonl"
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        _fsync_dir(d)
        self._lock = threading.Lock()
        self.keys: set[tuple[int, str]] = set()
        self.latency_s: list[float] = []
        self.rows = 0

    def append(self, row: dict, streamed: bool = True) -> bool:
        """Write ``row`` unless its (draw, controller) is in already; False if it was (or the journal is closed)."""
        key = (int(row["draw"]), row["controller"])
        line = (json.dumps(row, default=_json_default, separators=(",", ":")) + "\n").encode()
        with self._lock:
            if self._fd is None or key in self.keys:
                return False
            os.write(self._fd, line)
            self.keys.add(key)
            self.rows += 1
            t = row.get("finished_unix_s")
            if streamed and isinstance(t, float) and math.isfinite(t):
                self.latency_s.append(time.time() - t)
        return True

    def sync(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.fsync(self._fd)

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                try:
                    os.fsync(self._fd)
                finally:
                    os.close(self._fd)
                    self._fd = None

    def remove(self) -> None:
        """Delete the (closed) journal file: for when every row it holds is in the Parquet dataset."""
        self.close()
        self.path.unlink(missing_ok=True)
        _fsync_dir(self.path.parent)


def journal_files(out: Path) -> list[Path]:
    d = Path(out) / JOURNAL
    return sorted(d.glob("*.jsonl")) if d.is_dir() else []


def journal_rows(out: Path) -> list[dict]:
    """Every complete line of every journal file (a torn line, from a kill mid-write, is skipped)."""
    rows = []
    for f in journal_files(out):
        try:
            data = f.read_bytes()
        except OSError:
            continue
        for line in data.split(b"\n"):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if isinstance(r, dict) and "draw" in r and "controller" in r:
                rows.append(r)
    return rows


def compact_journals(out: Path) -> Path | None:
    """Move the journal's rows that the Parquet dataset lacks into one Parquet file; remove the journal.

    Returns the new file (None if there was nothing to add).  Safe at any instant: the Parquet file is
    complete (fsynced, renamed) before any journal file is removed, and readers skip a row the dataset
    has twice (the last good one wins).
    """
    files = journal_files(out)
    if not files:
        return None
    have = _parquet_done(out)
    rows, seen = [], set()
    for r in reversed(journal_rows(out)):            # the last line of a (draw, controller) wins
        key = (int(r["draw"]), r["controller"])
        if key in seen or key in have:
            continue
        seen.add(key)
        rows.append(r)
    new = write_chunk(out, rows[::-1]) if rows else None
    for f in files:
        try:
            f.unlink()
        except OSError:
            pass
    _fsync_dir(Path(out) / JOURNAL)
    return new
