"""One typed validation layer for the YAML a user gives: bounded parsing, then the shape.

Drake's typed loader (``yaml_load_typed``) assigns fields one by one and, on a value of the
wrong shape, says what C++ type it expected without naming the field (or names it ``'_'``,
or fails with ``could not convert string to float: 'a'``). So every scenario document goes
through this module first:

* :func:`load_yaml` parses with PyYAML's safe loader within caps: the text's size
  (:data:`MAX_YAML_BYTES`), the nesting depth (:data:`MAX_DEPTH`; PyYAML's composer recurses,
  so a deep document was a RecursionError) and the size of the document *with its aliases
  expanded* (:data:`MAX_NODES`; a 373-byte "billion laughs" file expanded to hundreds of MB).
  A key given twice in one mapping is refused (PyYAML and Drake keep the last one silently).
* :func:`check_shape` walks the document against the dataclass it describes (the field
  annotations: numbers, integers, booleans, strings, optionals, lists, mappings, nested
  dataclasses and lists of them, a union of a dataclass and a string, Drake's
  ``SimulatorConfig`` through its ``__fields__``) and names the first field whose value has
  the wrong shape, with its path (``robot.payload_events[1].t_s``) and the rule.

Values in messages are shown by :func:`shown`: at most :data:`SHOWN_CHARS` characters, so a
huge value never becomes a huge message. This module imports PyYAML and the standard library.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing

import yaml

from scara_drake.base.errors import ScenarioError

#: the largest YAML text read (a scenario file is a few hundred bytes; 1 MiB is thousands of runs)
MAX_YAML_BYTES = 1 << 20
#: the deepest nesting of mappings and lists (a scenario's own is 4)
MAX_DEPTH = 32
#: the most nodes of a document with its aliases expanded
MAX_NODES = 100_000
#: the longest value quoted in a message
SHOWN_CHARS = 80


def shown(value) -> str:
    """``repr(value)``, cut to :data:`SHOWN_CHARS` characters (the rest replaced by "...")."""
    text = _bounded_repr(value, SHOWN_CHARS + 1)
    return text if len(text) <= SHOWN_CHARS else text[:SHOWN_CHARS - 3] + "..."


def _bounded_repr(value, limit: int) -> str:
    """The start of ``repr(value)`` without building the whole of it (a shared, aliased
    structure can stand for gigabytes of text)."""
    if isinstance(value, dict):
        parts, size = [], 1
        for k, v in value.items():
            part = f"{_bounded_repr(k, limit)}: {_bounded_repr(v, limit)}"
            parts.append(part)
            size += len(part) + 2
            if size > limit:
                return "{" + ", ".join(parts) + ", ..."
        return "{" + ", ".join(parts) + "}"
    if isinstance(value, (list, tuple)):
        parts, size = [], 1
        for v in value:
            part = _bounded_repr(v, limit)
            parts.append(part)
            size += len(part) + 2
            if size > limit:
                return "[" + ", ".join(parts) + ", ..."
        return "[" + ", ".join(parts) + "]"
    text = repr(value)
    return text if len(text) <= limit else text[:limit]


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader with a depth cap and duplicate keys refused."""

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise _Refused(f"nested deeper than {MAX_DEPTH} levels (line {mark.line + 1})")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue  # merged pairs (<<: *base) may be overridden by the mapping's own keys
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    raise _Refused(f"a mapping key must be a plain value, not {shown(key)} "
                                   f"(line {key_node.start_mark.line + 1})") from None
                if key in seen:
                    raise _Refused(f"key {shown(key)} is given twice in one mapping (lines {seen[key] + 1} and "
                                   f"{key_node.start_mark.line + 1}): remove one")
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def _construct_local_tag(loader, suffix, node):
    """A node with a local tag (Drake's variants in a model directive: ``rotation: !Rpy
    {deg: [0, 0, 90]}``) as its plain value, for the shape check; Drake's loader reads the tag."""
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_BoundedLoader.add_multi_constructor("!", _construct_local_tag)


class Tagged(dict):
    """A mapping that YAML wrote with a local tag (Drake's ``!Rpy {deg: [...]}``): a dict for
    JSON, its tag kept for :func:`dump_plain`."""

    def __init__(self, tag: str, value):
        super().__init__(value)
        self.tag = tag


class _TaggedLoader(yaml.SafeLoader):
    pass


def _construct_tagged(loader, suffix, node):
    if isinstance(node, yaml.MappingNode):
        return Tagged(node.tag, loader.construct_mapping(node, deep=True))
    return _construct_local_tag(loader, suffix, node)


_TaggedLoader.add_multi_constructor("!", _construct_tagged)


def load_tagged(text: str):
    """The data of YAML text Drake wrote (``yaml_dump_typed``): plain values, a mapping with a
    local tag as :class:`Tagged`."""
    return yaml.load(text, Loader=_TaggedLoader)


class _PlainDumper(yaml.SafeDumper):
    def ignore_aliases(self, data):  # no anchors: each value written where it is
        return True


_PlainDumper.add_representer(Tagged, lambda dumper, data: dumper.represent_mapping(data.tag, dict(data)))
# a string that YAML 1.2 (Drake's reader) would take for a number is quoted ('1.0e3'; PyYAML's
# YAML 1.1 needs a dot and a signed exponent)
_PlainDumper.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"),
    list("-+0123456789."))
# a list of plain values inline ([0.0, 0.0, 0.0, 0.0]), anything else in blocks
_PlainDumper.add_representer(list, lambda dumper, data: dumper.represent_sequence(
    "tag:yaml.org,2002:seq", data, flow_style=all(not isinstance(v, (dict, list)) for v in data)))


def dump_plain(data) -> str:
    """``data`` as plain YAML: no ``!!str`` or other type tags (a string that would read as a
    number or a boolean is quoted), lists of plain values inline, keys in their order; only a
    :class:`Tagged` mapping keeps its tag (Drake's schema needs it to choose a rotation's kind)."""
    return yaml.dump(data, Dumper=_PlainDumper, sort_keys=False, default_flow_style=False, allow_unicode=True,
                     width=100)


class _Refused(Exception):
    pass


def _expanded_size(node, memo: dict) -> int:
    """Nodes of ``node`` with every alias expanded, computed without expanding (memoized)."""
    key = id(node)
    if key in memo:
        return memo[key]
    memo[key] = MAX_NODES + 1  # a cycle (an alias of an ancestor) is refused as too large
    if isinstance(node, yaml.SequenceNode):
        size = 1 + sum(_expanded_size(child, memo) for child in node.value)
    elif isinstance(node, yaml.MappingNode):
        size = 1 + sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    else:
        size = 1
    memo[key] = min(size, MAX_NODES + 1)
    return memo[key]


def load_yaml(text, where: str = "scenario"):
    """The data of a YAML document (None when empty), or ScenarioError naming ``where`` and
    the rule: not text, larger than :data:`MAX_YAML_BYTES`, not valid YAML, nested deeper than
    :data:`MAX_DEPTH`, more than :data:`MAX_NODES` nodes with its aliases expanded, or a key
    given twice in one mapping."""
    if not isinstance(text, str):
        raise ScenarioError(f"{where}: YAML text must be a str, got {type(text).__name__} {shown(text)}")
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_YAML_BYTES:
        raise ScenarioError(f"{where}: {size} bytes of YAML, more than the {MAX_YAML_BYTES} bytes a scenario "
                            "may have")
    loader = _BoundedLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if _expanded_size(node, {}) > MAX_NODES:
            raise _Refused(f"more than {MAX_NODES} values once its aliases are expanded (an alias bomb?)")
        return loader.construct_document(node)
    except _Refused as err:
        raise ScenarioError(f"{where}: {err}") from None
    except yaml.YAMLError as err:
        raise ScenarioError(f"{where}: not valid YAML: {' '.join(str(err).split())[:300]}") from None
    except RecursionError:
        raise ScenarioError(f"{where}: nested too deeply") from None
    finally:
        loader.dispose()


# ---------------------------------------------------------------------- shapes
_NUMBER = "a number"


def _describe(kind) -> str:
    """What a value of annotation ``kind`` is, in words."""
    origin = typing.get_origin(kind)
    if kind is float:
        return _NUMBER
    if kind is int:
        return "an integer"
    if kind is bool:
        return "true or false"
    if kind is str:
        return "a string"
    if origin in (list, tuple):
        (item,) = typing.get_args(kind)[:1] or (typing.Any,)
        return f"a list of {_plural(item)}"
    if origin is dict:
        return f"a mapping of names to {_plural(typing.get_args(kind)[1])}"
    if _is_record(kind):
        return f"a mapping of {kind.__name__} fields"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(kind) if a is not type(None))
    return "a value"


def _plural(kind) -> str:
    words = {float: "numbers", int: "integers", bool: "booleans", str: "strings"}
    if kind in words:
        return words[kind]
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return " or ".join(_plural(a) for a in typing.get_args(kind) if a is not type(None))
    if _is_record(kind):
        return f"mappings of {kind.__name__} fields"
    return "values"


def _record_fields(kind) -> dict | None:
    """name -> annotation of a dataclass or of a Drake binding with ``__fields__`` (SimulatorConfig)."""
    if dataclasses.is_dataclass(kind):
        hints = typing.get_type_hints(kind)
        return {f.name: hints.get(f.name, f.type) for f in dataclasses.fields(kind) if not f.name.startswith("_")}
    fields = getattr(kind, "__fields__", None)
    if isinstance(kind, type) and isinstance(fields, tuple) and all(hasattr(f, "name") for f in fields):
        return {f.name: f.type for f in fields}
    return None


def _is_record(kind) -> bool:
    return isinstance(kind, type) and _record_fields(kind) is not None


def _is_number(value) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    if isinstance(value, str):  # YAML 1.1 reads 1e308 (no dot) as a string; Drake's loader converts it
        try:
            float(value)
        except ValueError:
            return False
        return True
    return False


def _fits(value, kind) -> bool:
    """Whether ``value`` has the shape of ``kind`` at its top level (for a union's choice)."""
    if kind is typing.Any:
        return True
    if kind is type(None):
        return value is None
    if kind is float:
        return _is_number(value)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is bool:
        return isinstance(value, bool)
    if kind is str:
        return isinstance(value, str)
    origin = typing.get_origin(kind)
    if origin in (list, tuple):
        return isinstance(value, list)
    if origin is dict or _is_record(kind):
        return isinstance(value, dict)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in typing.get_args(kind))
    return True


def check_shape(doc, kind, where: str = "scenario", prefix: str = "") -> None:
    """ScenarioError naming the first value of ``doc`` whose shape does not match ``kind``
    (a dataclass, a Drake binding with ``__fields__``, or a typing annotation), with its path
    and the rule. Unknown fields of a record are refused with the fields it has."""

    opening = "scenario field" if where == "scenario" else f"{where}: field"

    def bad(path, value, rule):
        raise ScenarioError(f"{opening} {path or '(top)'} = {shown(value)}: {rule}")

    def walk(value, kind, path):
        if kind is typing.Any or str(getattr(kind, "__module__", "")).startswith("pydrake.common.schema"):
            return  # Drake's Transform and its variants (chosen by tags): Drake's loader checks them
        origin = typing.get_origin(kind)
        if origin in (typing.Union, types.UnionType):
            options = typing.get_args(kind)
            if value is None and type(None) in options:
                return
            for option in options:
                if option is not type(None) and _fits(value, option):
                    return walk(value, option, path)
            return bad(path, value, f"must be {_describe(kind)}")
        if value is None:
            return bad(path, value, f"must be {_describe(kind)} (remove the field for its default)")
        if not _fits(value, kind):
            return bad(path, value, f"must be {_describe(kind)}")
        if origin in (list, tuple):
            (item,) = typing.get_args(kind)[:1] or (typing.Any,)
            for i, v in enumerate(value):
                walk(v, item, f"{path}[{i}]")
            return
        if origin is dict:
            key_kind, item = typing.get_args(kind)
            for k, v in value.items():
                if not isinstance(k, str):
                    bad(f"{path}.{k}", v, "names must be strings")
                walk(v, item, f"{path}.{k}")
            return
        fields = _record_fields(kind) if isinstance(kind, type) else None
        if fields is None:
            return
        for k, v in value.items():
            name = f"{path}.{k}" if path else str(k)
            if k not in fields:
                bad(name, v, f"{kind.__name__} has no field {shown(k)}; its fields are {', '.join(fields)}")
            walk(v, fields[k], name)

    walk(doc, kind, prefix)
