"""A streaming ULog writer (PX4's log format), so Flight Review, PlotJuggler and pyulog read our logs.

The format is PX4's "ULog File Format" (docs.px4.io, dev_log/ulog_file_format):
a 16-byte header (magic, version 1, start timestamp in µs), a definitions
section (flag bits ``B``, formats ``F``, info ``I``, initial parameters ``P``)
and a data section (subscriptions ``A``, samples ``D``, log messages ``L``,
parameter changes ``P``, sync ``S``).  All integers little-endian, every
sample starts with ``uint64_t timestamp`` (µs).  ``pyulog`` has a
``write_ulog`` method, but it writes back a log it has read (whole log in
memory); a flight needs a writer that streams and survives being killed, hence
this module: rows go to the file as they come and :meth:`ULogWriter.flush` is
cheap, so a log cut off by SIGKILL is still readable up to the last flush.

API (for a companion, a simulator or a script)::

    from pmrac_mav.logs.ulog import ULogWriter

    with ULogWriter("flight.ulg", info={"sys_name": "pmrac-mav", "ver_sw": "0.1.0"},
                    params={"PMRAC_ARCH": 2}) as w:
        pos = w.add_topic("vehicle_local_position", [("x", "float"), ("y", "float"), ("z", "float")])
        est = w.add_topic("pmrac_estimates", [("lambda_hat", "float", 4), ("saturated", "uint8_t")])
        # topics are declared before the first sample; the definitions are written then
        w.write(pos, t_us, (0.1, 0.2, -2.0))               # values in field order, arrays flattened
        w.write(est, t_us, (1.0, 1.0, 0.5, 1.0, 0))
        w.log("offboard mode entered", t_us, level="INFO")  # shows in Flight Review's message list
        w.set_param("PMRAC_ARCH", 1, t_us)                  # a changed parameter
        w.flush()                                           # e.g. twice a second

For logs whose rows use the flight-log column vocabulary of
:mod:`pmrac_mav.sim.log` (``pos_n``, ``ref_n``, ``lambda_hat_1``, ...), use
:class:`FlightULog`: it declares the topics of :data:`FLIGHT_TOPICS` once and
writes one sample per topic and row (``write_row(t_us, get)`` with
``get(column, default)``).  Topic and field names follow PX4 where a PX4
topic means the same thing (``vehicle_local_position``: x, y, z, vx, vy, vz
in NED metres; ``vehicle_local_position_setpoint``: x, y, z); the P-MRAC
quantities have their own ``pmrac_*`` topics.  Only the fields listed are
present (a subset of PX4's).

Values that are not finite are written as NaN (ULog floats can hold them);
integers out of their type's range raise :class:`ValueError` rather than
wrap around.
"""

from __future__ import annotations

import math
import os
import struct
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

MAGIC = b"\x55\x4c\x6f\x67\x01\x12\x35"
VERSION = 1
SYNC_MAGIC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"

_TYPES = {  # ULog type -> struct code
    "int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i", "uint32_t": "I",
    "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d", "bool": "?", "char": "c",
}
LOG_LEVELS = {"EMERG": 0, "ALERT": 1, "CRIT": 2, "ERR": 3, "WARNING": 4, "NOTICE": 5, "INFO": 6, "DEBUG": 7}
"""Syslog levels of ``L`` messages (written as the ASCII digit, as PX4 does)."""


class ULogError(ValueError):
    """Misuse of the writer (a topic declared late, a wrong number of values, a bad name)."""


def _check_name(name: str, what: str) -> None:
    if not name or not all(c.isalnum() or c == "_" for c in name) or name[0].isdigit():
        raise ULogError(f"{what} {name!r}: use letters, digits and '_' (not first a digit)")


class Topic:
    """One logged message type: its format and its packer (made by :meth:`ULogWriter.add_topic`)."""

    def __init__(self, name: str, fields: Sequence[tuple], msg_id: int, multi_id: int = 0):
        _check_name(name, "topic")
        self.name, self.msg_id, self.multi_id = name, msg_id, multi_id
        codes, parts, self.fields = [], ["uint64_t timestamp"], []
        seen = {"timestamp"}
        for f in fields:
            fname, ftype = f[0], f[1]
            n = int(f[2]) if len(f) > 2 else 1
            _check_name(fname, "field")
            if fname in seen:
                raise ULogError(f"topic {name}: field {fname!r} twice")
            seen.add(fname)
            if ftype not in _TYPES or ftype == "char":
                raise ULogError(f"topic {name}: field {fname}: type {ftype!r} not one of "
                                f"{', '.join(t for t in _TYPES if t != 'char')}")
            if n < 1:
                raise ULogError(f"topic {name}: field {fname}: array length must be >= 1")
            codes.append(f"{n}{_TYPES[ftype]}" if n > 1 else _TYPES[ftype])
            parts.append(f"{ftype}[{n}] {fname}" if n > 1 else f"{ftype} {fname}")
            self.fields.append((fname, ftype, n))
        self.format = f"{name}:" + "".join(p + ";" for p in parts)
        self.n_values = sum(n for _, _, n in self.fields)
        self._kinds = [t for _, t, n in self.fields for _ in range(n)]
        self._struct = struct.Struct("<HBHQ" + "".join(codes))
        self._size = self._struct.size - 3  # msg_size excludes the 3-byte message header

    def pack(self, t_us: int, values: Sequence) -> bytes:
        if len(values) != self.n_values:
            raise ULogError(f"topic {self.name}: {self.n_values} values expected, got {len(values)}")
        vals = []
        for v, kind in zip(values, self._kinds):
            if kind in ("float", "double"):
                v = float(v)
            elif kind == "bool":
                v = bool(v)
            else:
                v = int(v)
            vals.append(v)
        try:
            return self._struct.pack(self._size, ord("D"), self.msg_id, int(t_us), *vals)
        except struct.error as exc:
            raise ULogError(f"topic {self.name}: {exc}") from None


class ULogWriter:
    """Write a ULog file as the data comes (module docstring)."""

    def __init__(self, path: str | Path, *, start_us: int | None = None, info: dict | None = None,
                 params: dict | None = None, sync_every_s: float = 1.0):
        for k in dict(info or {}):
            _check_name(k, "info key")
        for k in dict(params or {}):
            _check_name(k, "parameter")
        self.path = Path(path)
        self._fh = self.path.open("wb")
        self.start_us = int(time.monotonic() * 1e6) if start_us is None else int(start_us)
        self._info = dict(info or {})
        self._params = dict(params or {})
        self._topics: list[Topic] = []
        self._started = False
        self._sync_every_us = int(sync_every_s * 1e6) if sync_every_s > 0 else 0
        self._last_sync_us: int | None = None
        self.samples = 0

    # -------------------------------------------------------------- definitions
    def add_topic(self, name: str, fields: Iterable[tuple], multi_id: int = 0) -> Topic:
        """Declare a topic: ``fields`` are ``(name, type)`` or ``(name, type, array_length)``."""
        if self._started:
            raise ULogError(f"topic {name}: declare every topic before the first sample")
        if any(t.name == name and t.multi_id == multi_id for t in self._topics):
            raise ULogError(f"topic {name} (instance {multi_id}) declared twice")
        same = [t for t in self._topics if t.name == name]
        topic = Topic(name, list(fields), msg_id=len(self._topics), multi_id=multi_id)
        if same and same[0].format != topic.format:
            raise ULogError(f"topic {name}: instances must share one format")
        self._topics.append(topic)
        return topic

    def start(self) -> None:
        """Write header and definitions (done by the first sample or message if not called)."""
        if self._started:
            return
        self._started = True
        out = bytearray(MAGIC + bytes([VERSION]) + struct.pack("<Q", self.start_us))
        out += self._msg("B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0))
        for fmt in dict.fromkeys(t.format for t in self._topics):
            out += self._msg("F", fmt.encode())
        for k, v in self._info.items():
            out += self._msg("I", _key_value(k, v))
        for k, v in self._params.items():
            out += self._msg("P", _param(k, v))
        for t in self._topics:
            out += self._msg("A", struct.pack("<BH", t.multi_id, t.msg_id) + t.name.encode())
        self._fh.write(out)

    # --------------------------------------------------------------------- data
    def write(self, topic: Topic, t_us: int, values: Sequence) -> None:
        """One sample of ``topic`` at ``t_us`` (µs, same clock as ``start_us``); values in field order."""
        if not self._started:
            self.start()
        t_us = int(t_us)
        if self._sync_every_us and (self._last_sync_us is None
                                    or t_us - self._last_sync_us >= self._sync_every_us):
            self._fh.write(self._msg("S", SYNC_MAGIC))
            self._last_sync_us = t_us
        self._fh.write(topic.pack(t_us, values))
        self.samples += 1

    def log(self, text: str, t_us: int, level: str | int = "INFO") -> None:
        """A text message (``L``), e.g. a mode change or an autopilot STATUSTEXT."""
        if not self._started:
            self.start()
        lv = LOG_LEVELS.get(level, level) if isinstance(level, str) else int(level)
        if not isinstance(lv, int) or not 0 <= lv <= 7:
            raise ULogError(f"log level {level!r} not one of {', '.join(LOG_LEVELS)} or 0..7")
        body = struct.pack("<BQ", ord(str(lv)), int(t_us)) + text.encode("utf-8", "replace")[:60000]
        self._fh.write(self._msg("L", body))

    def set_param(self, name: str, value: int | float, t_us: int | None = None) -> None:
        """A parameter value changed in flight (``P`` in the data section)."""
        _check_name(name, "parameter")
        if not self._started:
            self._params[name] = value
            return
        self._fh.write(self._msg("P", _param(name, value)))

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if self._fh.closed:
            return
        if not self._started:
            self.start()
        self._fh.flush()
        try:
            os.fsync(self._fh.fileno())
        except OSError:
            pass
        self._fh.close()

    def __enter__(self) -> "ULogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @staticmethod
    def _msg(kind: str, body: bytes) -> bytes:
        if len(body) > 0xFFFF:
            raise ULogError(f"ULog message {kind!r} too long ({len(body)} bytes)")
        return struct.pack("<HB", len(body), ord(kind)) + body


def _key_value(key: str, value) -> bytes:
    if isinstance(value, bool):
        value = int(value)
    if isinstance(value, str):
        data = value.encode("utf-8")
        k = f"char[{len(data)}] {key}"
    elif isinstance(value, int):
        k, data = f"int32_t {key}", struct.pack("<i", value)
    elif isinstance(value, float):
        k, data = f"float {key}", struct.pack("<f", value)
    else:
        raise ULogError(f"info {key}: a str, int or float, got {type(value).__name__}")
    kb = k.encode()
    return struct.pack("<B", len(kb)) + kb + data


def _param(name: str, value) -> bytes:
    """Parameters are int32_t or float, as in PX4."""
    if isinstance(value, bool) or isinstance(value, int):
        return _key_value(name, int(value))
    if isinstance(value, float):
        return _key_value(name, value)
    raise ULogError(f"parameter {name}: an int or float, got {type(value).__name__}")


# ------------------------------------------------------------- flight-log topics
_NED, _FRD, _ROT = ("n", "e", "d"), ("x", "y", "z"), ("1", "2", "3", "4")


def flight_topics(rotors=_ROT) -> tuple[tuple[str, tuple[tuple[str, str, tuple[str, ...]], ...]], ...]:
    """Topic -> fields (name, type, flight-log columns; several columns make an array field), for a
    vehicle whose per-rotor columns are named by ``rotors`` ("1".."n")."""
    def per_rotor(prefix):
        return tuple(f"{prefix}_{i}" for i in rotors)

    return (
        ("vehicle_local_position", (("x", "float", ("pos_n",)), ("y", "float", ("pos_e",)),
                                    ("z", "float", ("pos_d",)), ("vx", "float", ("vel_n",)),
                                    ("vy", "float", ("vel_e",)), ("vz", "float", ("vel_d",)))),
        ("vehicle_local_position_setpoint", (("x", "float", ("ref_n",)), ("y", "float", ("ref_e",)),
                                             ("z", "float", ("ref_d",)))),
        ("pmrac_attitude", (("roll", "float", ("roll",)), ("pitch", "float", ("pitch",)),
                            ("yaw", "float", ("yaw",)))),
        ("vehicle_angular_velocity", (("xyz", "float", ("rate_x", "rate_y", "rate_z")),)),
        ("pmrac_thrust", (("cmd", "float", per_rotor("thrust_cmd")),
                          ("act", "float", per_rotor("thrust_act")),
                          ("saturated", "uint8_t", ("saturated",)))),
        ("pmrac_estimates", (("lambda_hat", "float", per_rotor("lambda_hat")),
                             ("collective_hat", "float", ("collective_hat",)),
                             ("pattern_hat", "float", per_rotor("pattern_hat")),
                             ("theta_d_pos", "float", tuple(f"theta_d_pos_{a}" for a in _NED)),
                             ("theta_d_att", "float", tuple(f"theta_d_att_{a}" for a in _FRD)),
                             ("e_pos", "float", tuple(f"e_pos_{a}" for a in _NED)),
                             ("e_att", "float", tuple(f"e_att_{a}" for a in _FRD)))),
        ("pmrac_rotor_loss", (("rotor_lost", "uint8_t", ("rotor_lost",)),
                              ("failure_mode", "uint8_t", ("failure_mode",)),
                              ("spin_rate", "float", ("spin_rate",)))),
        ("pmrac_truth", (("lambda_true", "float", per_rotor("lambda_true")),
                         ("wind", "float", tuple(f"wind_{a}" for a in _NED)))),
    )


FLIGHT_TOPICS = flight_topics()
"""The flight topics of a quad (:func:`flight_topics` of rotors 1..4)."""


def rotors_of(columns: Iterable[str]) -> tuple[str, ...]:
    """Rotor names of the per-rotor columns among ``columns`` (``thrust_cmd_i``); a quad's if there are none."""
    names = tuple(c[len("thrust_cmd_"):] for c in columns if c.startswith("thrust_cmd_"))
    return names or _ROT


class FlightULog:
    """A :class:`ULogWriter` fed with rows in the flight-log column vocabulary (module docstring).

    ``columns`` limits the topics of :func:`flight_topics` (for the rotors
    those columns name) to those with at least one of the given columns (e.g.
    a companion has no ``lambda_true``);
    ``extra`` declares more topics, always written:
    ``{topic: [(field, type, (column, ...)), ...]}``.
    """

    def __init__(self, path: str | Path, *, columns: Iterable[str] | None = None,
                 extra: dict | None = None, info: dict | None = None, params: dict | None = None,
                 start_us: int = 0):
        from .. import __version__

        meta = {"sys_name": "pmrac-mav", "ver_sw": __version__}
        meta.update(info or {})
        self.writer = ULogWriter(path, start_us=start_us, info=meta, params=params)
        columns = None if columns is None else list(columns)
        have = None if columns is None else set(columns)
        topics = FLIGHT_TOPICS if columns is None else flight_topics(rotors_of(columns))
        specs = [(k, v, False) for k, v in topics]
        specs += [(k, tuple(v), True) for k, v in (extra or {}).items()]
        self._plan: list[tuple[Topic, list[str], list[str]]] = []
        for name, fields, always in specs:
            cols = [c for _, _, cs in fields for c in cs]
            if not always and have is not None and not any(c in have for c in cols):
                continue
            topic = self.writer.add_topic(name, [(f, t, len(cs)) for f, t, cs in fields])
            kinds = [t for _, t, cs in fields for _ in cs]
            self._plan.append((topic, cols, kinds))

    @property
    def topics(self) -> list[str]:
        return [t.name for t, _, _ in self._plan]

    def write_row(self, t_us: int, get: Callable[[str, float], float]) -> None:
        """One sample per topic; ``get(column, default)`` gives a row value (NaN when absent)."""
        for topic, cols, kinds in self._plan:
            vals = []
            for c, k in zip(cols, kinds):
                v = get(c, math.nan)
                if k not in ("float", "double"):
                    v = 0 if v is None or not math.isfinite(float(v)) else int(v)
                vals.append(v)
            self.writer.write(topic, t_us, vals)

    def log(self, text: str, t_us: int, level: str | int = "INFO") -> None:
        self.writer.log(text, t_us, level)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> "FlightULog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["ULogWriter", "Topic", "ULogError", "FlightULog", "FLIGHT_TOPICS", "flight_topics", "rotors_of",
           "LOG_LEVELS"]
