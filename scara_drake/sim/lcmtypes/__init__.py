"""The LCM message types of the SCARA driver interface, made from their ``.lcm`` sources, and
the check of an LCM URL (this package needs no Drake: the command line's flags use it).

``lcmt_scara_status.lcm`` and ``lcmt_scara_command.lcm`` (next to this file) are the
definitions a robot's driver implements (``lcm-gen`` turns them into C, C++, Java or Python).
This module reads the same two files and makes Python classes with the interface of
``lcm-gen``'s Python output (``encode()``, ``decode(data)``, ``_get_packed_fingerprint()``,
the fields as attributes), so the ``.lcm`` file is the only definition and the bytes on the
wire are those of any ``lcm-gen`` implementation: the 8-byte fingerprint (LCM's hash of the
members' names, types and dimensions, rotated by one bit), then the members in order, big
endian (tests/test_lcm.py checks the hash against Drake's packaged messages and the layout
against Drake's ``lcmt_iiwa_command``).

Only what these messages use is supported: primitive members and one-dimensional arrays whose
length is an earlier integer member or a constant.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

from scara_drake.base.errors import ConfigError

#: LCM's primitive types and their struct codes (big endian on the wire)
PRIMITIVES = {"int8_t": "b", "int16_t": "h", "int32_t": "i", "int64_t": "q", "float": "f", "double": "d",
              "boolean": "?", "byte": "B"}
_MASK = (1 << 64) - 1
_MEMBER = re.compile(r"^\s*(\w+)\s+(\w+)\s*(?:\[\s*(\w+)\s*\])?\s*;\s*$")


def _signed(v: int) -> int:
    v &= _MASK
    return v - (1 << 64) if v >> 63 else v


def _hash_update(v: int, c: int) -> int:  # lcm-gen: v = ((v << 8) ^ (v >> 55)) + c, on int64
    return _signed(((v << 8) ^ (v >> 55)) + c)


def _hash_string(v: int, s: str) -> int:
    v = _hash_update(v, len(s))
    for c in s.encode("ascii"):
        v = _hash_update(v, c)
    return v


def struct_hash(members) -> int:
    """LCM's hash of a struct (lcm-gen's ``lcm_struct_hash``, unsigned): of each member's name,
    its type if primitive, and its dimensions (mode 0 constant, 1 variable, and the size's
    text). ``members``: (name, type, dimension or None) in order."""
    v = 0x12345678
    for name, type_, dim in members:
        v = _hash_string(v, name)
        if type_ in PRIMITIVES or type_ == "string":
            v = _hash_string(v, type_)
        dims = [] if dim is None else [dim]
        v = _hash_update(v, len(dims))
        for d in dims:
            v = _hash_update(v, 0 if d.isdigit() else 1)
            v = _hash_string(v, d)
    return v & _MASK


def fingerprint(members) -> bytes:
    """The 8 bytes that open every encoded message: the hash rotated left by one bit (what
    lcm-gen's ``_get_hash_recursive`` returns for a struct without nested structs)."""
    h = struct_hash(members)
    return struct.pack(">Q", ((h << 1) & _MASK) + (h >> 63))


def parse_lcm(text: str) -> tuple[str, tuple]:
    """(struct name, members) of the one struct in an ``.lcm`` source."""
    text = re.sub(r"//[^\n]*", "", re.sub(r"/\*.*?\*/", "", text, flags=re.S))
    found = re.search(r"struct\s+(\w+)\s*\{(.*?)\}", text, flags=re.S)
    if found is None:
        raise ValueError("no struct in this .lcm source")
    members = []
    for statement in found.group(2).split(";"):
        if not statement.strip():
            continue
        match = _MEMBER.match(statement + ";")
        if match is None:
            raise ValueError(f"cannot read the member {statement.strip()!r}")
        type_, name, dim = match.groups()
        if type_ not in PRIMITIVES:
            raise ValueError(f"member {name!r}: type {type_!r} is not supported here")
        members.append((name, type_, dim))
    return found.group(1), tuple(members)


class LcmMessage:
    """Base of the message classes: attributes named as the members, zero (or empty) by
    default; ``encode()`` and ``decode(data)`` as lcm-gen's Python classes (a run of scalar
    members is packed by one precompiled ``struct.Struct``: a status is coded in ~10 us)."""

    __slots__ = ()
    _members: tuple = ()
    _plan: tuple = ()
    _packed_fingerprint = b""

    def __init__(self):
        for name, type_, dim in self._members:
            setattr(self, name, [] if dim is not None else (0.0 if type_ in ("float", "double") else 0))

    def encode(self) -> bytes:
        parts = [self._packed_fingerprint]
        for kind, a, b, c in self._plan:
            if kind == 0:  # a run of scalars: (0, Struct, names, None)
                parts.append(a.pack(*[getattr(self, name) for name in b]))
            else:  # an array: (1, name, struct code, length member or constant)
                n = c if isinstance(c, int) else getattr(self, c)
                values = getattr(self, a)
                if len(values) < n:
                    raise ValueError(f"{type(self).__name__}.{a} has {len(values)} entries, {c} = {n}")
                parts.append(struct.pack(f">{n}{b}", *values[:n]))
        return b"".join(parts)

    @classmethod
    def decode(cls, data):
        if hasattr(data, "read"):
            data = data.read()
        data = bytes(data)
        if data[:8] != cls._packed_fingerprint:
            raise ValueError("Decode error")
        self = cls.__new__(cls)
        offset = 8
        try:
            for kind, a, b, c in cls._plan:
                if kind == 0:
                    for name, value in zip(b, a.unpack_from(data, offset)):
                        setattr(self, name, value)
                    offset += a.size
                else:
                    n = c if isinstance(c, int) else getattr(self, c)
                    if n < 0:
                        raise ValueError("Decode error")
                    setattr(self, a, struct.unpack_from(f">{n}{b}", data, offset))
                    offset += n * struct.calcsize(b)
        except struct.error:
            raise ValueError("Decode error") from None
        return self

    @classmethod
    def _get_packed_fingerprint(cls) -> bytes:
        return cls._packed_fingerprint

    @classmethod
    def _get_hash_recursive(cls, parents) -> int:
        return struct.unpack(">Q", cls._packed_fingerprint)[0]

    def get_hash(self) -> int:
        return struct.unpack(">Q", self._packed_fingerprint)[0]

    def __repr__(self):
        fields = ", ".join(f"{name}={getattr(self, name)!r}" for name, _, _ in self._members)
        return f"{type(self).__name__}({fields})"


def _plan(members) -> tuple:
    """The coding steps of ``members``: runs of scalars as one Struct, arrays one by one."""
    steps, run = [], []

    def close():
        if run:
            steps.append((0, struct.Struct(">" + "".join(PRIMITIVES[t] for _, t in run)), tuple(n for n, _ in run),
                          None))
            run.clear()

    for name, type_, dim in members:
        if dim is None:
            run.append((name, type_))
        else:
            close()
            steps.append((1, name, PRIMITIVES[type_], int(dim) if dim.isdigit() else dim))
    close()
    return tuple(steps)


def make_message_class(name: str, members) -> type:
    """A message class for ``members`` (see :func:`parse_lcm`)."""
    members = tuple(members)
    return type(name, (LcmMessage,), {"__slots__": tuple(m[0] for m in members), "_members": members,
                                      "_plan": _plan(members), "_packed_fingerprint": fingerprint(members),
                                      "__module__": __name__})


#: the folder of the .lcm sources
SOURCES = Path(__file__).resolve().parent


def load(name: str) -> type:
    """The message class of ``SOURCES / (name + ".lcm")``."""
    struct_name, members = parse_lcm((SOURCES / f"{name}.lcm").read_text())
    if struct_name != name:
        raise ValueError(f"{name}.lcm defines {struct_name!r}")
    return make_message_class(name, members)


#: LCM over UDP multicast, time-to-live 0: the messages stay on this machine (a robot on the
#: network needs ttl=1 and a route to it)
DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"
_UDPM = re.compile(r"^udpm://(\d{1,3})\.(\d{1,3})\.(\d{1,3})\.(\d{1,3}):(\d{1,5})(\?(.*))?$")


def check_lcm_url(url: str, *, what: str = "--lcm", in_process: bool = False) -> str:
    """``url`` if it is an LCM URL this link can use, else a ConfigError naming it and the
    rule: ``udpm://GROUP:PORT[?ttl=N]`` with a multicast group (224.0.0.0-239.255.255.255), a
    port 1-65535 and a time-to-live 0-255, or ``memq://`` (one process only, ``in_process``)."""
    rule = "an LCM URL udpm://GROUP:PORT?ttl=N (a multicast GROUP 224.0.0.0-239.255.255.255, PORT 1-65535, " \
           "ttl 0-255; ttl=0 keeps it on this machine)"
    if not isinstance(url, str) or not url.strip():
        raise ConfigError(f"{what} {url!r}: give {rule}")
    if url == "memq://":
        if in_process:
            return url
        raise ConfigError(f"{what} {url!r}: memq:// connects systems inside one process only; the driver and the "
                          f"controller are two: give {rule}")
    match = _UDPM.match(url)
    if match is None:
        raise ConfigError(f"{what} {url!r}: not {rule}")
    octets = [int(g) for g in match.groups()[:4]]
    port = int(match.group(5))
    if any(o > 255 for o in octets) or not 224 <= octets[0] <= 239:
        raise ConfigError(f"{what} {url!r}: {'.'.join(map(str, octets))} is not a multicast group "
                          "(224.0.0.0-239.255.255.255)")
    if not 1 <= port <= 65535:
        raise ConfigError(f"{what} {url!r}: port {port} must be within 1-65535")
    for option in filter(None, (match.group(7) or "").split("&")):
        key, _, value = option.partition("=")
        if key == "ttl":
            if not value.isdigit() or int(value) > 255:
                raise ConfigError(f"{what} {url!r}: ttl={value} must be an integer 0-255")
        elif key == "recv_buf_size":
            if not value.isdigit() or not 0 < int(value) <= 1 << 30:
                raise ConfigError(f"{what} {url!r}: recv_buf_size={value} must be an integer 1-{1 << 30}")
        else:
            raise ConfigError(f"{what} {url!r}: unknown option {key!r} (ttl and recv_buf_size are known)")
    return url



lcmt_scara_status = load("lcmt_scara_status")
lcmt_scara_command = load("lcmt_scara_command")

__all__ = ["lcmt_scara_status", "lcmt_scara_command", "LcmMessage", "fingerprint", "parse_lcm", "struct_hash",
           "make_message_class", "check_lcm_url", "DEFAULT_URL"]
