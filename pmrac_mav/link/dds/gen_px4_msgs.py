"""Generate :mod:`pmrac_mav.link.dds.px4_msgs` from a PX4 source tree.

Usage::

    python -m pmrac_mav.link.dds.gen_px4_msgs /path/to/PX4-Autopilot [-o px4_msgs.py]

Reads the ``.msg`` files (``msg/versioned/<Name>.msg`` first, then
``msg/<Name>.msg``) and ``src/modules/uxrce_dds_client/dds_topics.yaml`` and
writes one module of cyclonedds IDL dataclasses with the type names PX4's
uXRCE-DDS client registers (``px4_msgs::msg::dds_::<Name>_``), the fields in
``.msg`` order (that is the order PX4's Micro-CDR serialiser writes them, XCDR1
alignment), each message's ``MESSAGE_VERSION`` and integer constants, and the
topic table (name, direction, rate limit from ``dds_topics.yaml``).

Only the messages in :data:`MESSAGES` are generated: what the companion and
the SITL's DDS face use. The test suite regenerates the module from the PX4
tree named by ``PX4_SITL_DIR`` (when set) and compares it with the checked-in
copy, so a PX4 message change shows up as a failing test, not as garbage on
the wire.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

# (message name, topic base name in dds_topics.yaml or None)
MESSAGES: tuple[str, ...] = (
    # PX4 -> companion
    "VehicleOdometry", "VehicleAttitude", "SensorCombined", "VehicleStatus", "VehicleLandDetected",
    "VehicleCommandAck", "VehicleLocalPosition", "VehicleAngularVelocity", "TimesyncStatus",
    "VehicleControlMode",
    # companion -> PX4
    "OffboardControlMode", "ActuatorMotors", "VehicleCommand", "VehicleThrustSetpoint",
    "VehicleTorqueSetpoint", "VehicleRatesSetpoint",
)

_PRIMS = {
    "bool": "bool", "byte": "types.uint8", "char": "types.uint8",
    "int8": "types.int8", "uint8": "types.uint8", "int16": "types.int16", "uint16": "types.uint16",
    "int32": "types.int32", "uint32": "types.uint32", "int64": "types.int64", "uint64": "types.uint64",
    "float32": "types.float32", "float64": "types.float64",
}
_FIELD_RE = re.compile(r"^([A-Za-z0-9_/]+)(\[(\d+)\])?\s+([a-z][a-z0-9_]*)\s*$")
_CONST_RE = re.compile(r"^([A-Za-z0-9_]+)\s+([A-Z][A-Z0-9_]*)\s*=\s*(-?[0-9]+)\s*$")


class MsgError(ValueError):
    pass


def parse_msg(path: Path) -> tuple[list[tuple[str, int | None, str]], dict[str, int]]:
    """Fields ``[(type, array length or None, name)]`` and integer constants of one ``.msg``."""
    fields, consts = [], {}
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        c = _CONST_RE.match(line)
        if c:
            consts[c.group(2)] = int(c.group(3))
            continue
        f = _FIELD_RE.match(line)
        if not f:
            raise MsgError(f"{path}:{n}: cannot parse {raw.strip()!r}")
        typ, _, length, name = f.groups()
        if typ not in _PRIMS:
            raise MsgError(f"{path}:{n}: nested type {typ!r} is not supported by this generator")
        fields.append((typ, int(length) if length else None, name))
    return fields, consts


_SIZES = {"bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2, "int32": 4,
          "uint32": 4, "int64": 8, "uint64": 8, "float32": 4, "float64": 8}


def ucdr_size(fields) -> int:
    """Serialised size as PX4's ``Tools/msg/templates/ucdr/msg.h.em`` computes it (each field
    aligned to its element size, at most 8)."""
    offset = 0
    for typ, length, _ in fields:
        size = _SIZES[typ]
        offset += (size - offset % size) & (size - 1)
        offset += size * (length or 1)
    return offset


def find_msg(px4: Path, name: str) -> Path:
    for p in (px4 / "msg" / "versioned" / f"{name}.msg", px4 / "msg" / f"{name}.msg"):
        if p.is_file():
            return p
    raise MsgError(f"{px4}: no msg/versioned/{name}.msg or msg/{name}.msg")


def parse_topics(px4: Path) -> list[dict]:
    """The topic table of ``dds_topics.yaml`` (a tiny reader for its fixed layout, no YAML dependency)."""
    path = px4 / "src" / "modules" / "uxrce_dds_client" / "dds_topics.yaml"
    out, section, cur = [], None, None
    for raw in path.read_text().splitlines():
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        if not line.startswith(" ") and line.endswith(":"):
            section = line[:-1]
            continue
        s = line.strip()
        if s.startswith("- topic:"):
            cur = {"section": section, "topic": s.split(":", 1)[1].strip()}
            out.append(cur)
        elif cur is not None and ":" in s:
            key, val = (x.strip() for x in s.split(":", 1))
            cur[key] = val
    return out


def _camel_to_snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def generate(px4: Path) -> str:
    px4 = Path(px4)
    try:
        rev = subprocess.run(["git", "-C", str(px4), "log", "-1", "--format=%H %cs"], capture_output=True,
                             text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        rev = "unknown"
    topics = parse_topics(px4)
    lines = [
        '"""px4_msgs types for DDS, generated by ``python -m pmrac_mav.link.dds.gen_px4_msgs`` -- do not edit.',
        "",
        f"Source: PX4-Autopilot {rev} (msg/, msg/versioned/, dds_topics.yaml).",
        "Type names are those PX4's uXRCE-DDS client registers; fields are in .msg order",
        "(PX4 serialises them in that order, XCDR1). Topic names get ``_v<N>`` when",
        "``MESSAGE_VERSION`` N > 0 (PX4's ``generate_topic_name``).",
        '"""',
        "# ruff: noqa: E501",
        "# no `from __future__ import annotations`: cyclonedds resolves the annotations eagerly",
        "from dataclasses import dataclass, field",
        "",
        "from cyclonedds.idl import IdlStruct",
        "import cyclonedds.idl.types as types",
        "",
        f"PX4_SOURCE = {rev!r}",
        "",
    ]
    versions, by_type = {}, {}
    for name in MESSAGES:
        path = find_msg(px4, name)
        fields, consts = parse_msg(path)
        version = consts.pop("MESSAGE_VERSION", 0)
        versions[name] = version
        lines += ["", "@dataclass",
                  f'class {name}(IdlStruct, typename="px4_msgs::msg::dds_::{name}_"):',
                  f'    """{path.relative_to(px4)} (MESSAGE_VERSION {version})."""',
                  "",
                  f"    MESSAGE_VERSION = {version}",
                  f"    UCDR_SIZE = {ucdr_size(fields)}  # bytes PX4's Micro-CDR serialiser writes (XCDR1)"]
        for k, v in consts.items():
            lines.append(f"    {k} = {v}")
        lines.append("")
        for typ, length, fname in fields:
            t = _PRIMS[typ]
            if length is None:
                default = "False" if typ == "bool" else ("0.0" if typ.startswith("float") else "0")
                lines.append(f"    {fname}: {t} = {default}")
            else:
                zero = "False" if typ == "bool" else ("0.0" if typ.startswith("float") else "0")
                lines.append(f"    {fname}: types.array[{t}, {length}] = field(default_factory=lambda: [{zero}] * {length})")
        by_type[name] = path
    lines += ["", "", f"MESSAGES = {{name: cls for name, cls in ("]
    lines += [f"    ({n!r}, {n})," for n in MESSAGES]
    lines += [")}", "", "", "# dds_topics.yaml: (topic without leading '/', message name, direction, rate limit Hz or None)",
              "TOPICS = ("]
    for t in topics:
        typ = t.get("type", "").rsplit("::", 1)[-1]
        direction = {"publications": "out", "subscriptions": "in", "subscriptions_multi": "in"}.get(t["section"], "?")
        rate = t.get("rate_limit")
        rate_s = repr(float(rate)) if rate else "None"
        lines.append(f"    ({t['topic'].lstrip('/')!r}, {typ!r}, {direction!r}, {rate_s}),")
    lines += [")", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("px4", type=Path, help="PX4-Autopilot source tree")
    ap.add_argument("-o", "--output", type=Path, default=Path(__file__).with_name("px4_msgs.py"))
    a = ap.parse_args(argv)
    try:
        text = generate(a.px4)
    except (MsgError, OSError) as e:
        print(f"gen_px4_msgs: {e}", file=sys.stderr)
        return 1
    a.output.write_text(text)
    print(f"wrote {a.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
