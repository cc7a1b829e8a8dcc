"""
Field paths like `pose.position.x`, `data[0:3]` or `linear_acceleration`, checked against a type.

A path is compiled once against the message type's definition (a rosbags typestore's fielddefs,
which hold the same .msg structure as the rclpy classes) into leaves: an attribute chain plus an
optional index or slice. At run time a leaf only does getattr and numpy indexing, so the same
compiled selector reads an rclpy message, a rosbags-deserialized one or any object whose
attributes have those names. A path that ends at a nested message (a Vector3, a Pose) expands to
its numeric fields in definition order.
"""

from dataclasses import dataclass
import re

from rosbags.interfaces import Nodetype

# ROS base types a vector may hold; strings, byte and char have no numeric reading.
NUMERIC = frozenset({
    'bool', 'int8', 'uint8', 'int16', 'uint16', 'int32', 'uint32', 'int64', 'uint64',
    'float32', 'float64'})

_SEGMENT = re.compile(r'^([A-Za-z_][A-Za-z0-9_]*)(?:\[([^\]]*)\])?$')
_INT = re.compile(r'^-?[0-9]+$')


class SelectorError(ValueError):
    """A field path that does not fit the message type; the text says what and where."""


@dataclass(frozen=True)
class Leaf:
    """One contiguous block of a vector: a scalar field or a run of array elements."""

    chain: str  # dotted attribute chain, as operator.attrgetter takes it
    index: object  # None (scalar), an int, or a slice with concrete start/stop/step
    size: int  # number of values this leaf contributes
    labels: tuple  # one readable name per value, e.g. ('data[0]', 'data[1]')


def parse_path(path):
    """Split `a.b[1:3]` into [('a', None), ('b', '1:3')]; raise SelectorError if malformed."""
    if not isinstance(path, str) or not path.strip():
        raise SelectorError(f'a field path must be a non-empty string, got {path!r}')
    segments = []
    for part in path.strip().split('.'):
        match = _SEGMENT.match(part)
        if not match:
            raise SelectorError(
                f'field path {path!r}: {part!r} is not a field name with an optional '
                f'[index] or [start:stop] (e.g. pose.position.x, data[0:3])')
        segments.append((match.group(1), match.group(2)))
    return segments


def _subscript(text, length, path):
    """Turn '2' or '0:3' or '::2' into an int or slice; length None means a sequence."""
    text = text.strip()
    if _INT.match(text):
        index = int(text)
        if length is None and index < 0:
            raise SelectorError(
                f'field path {path!r}: a negative index needs a fixed-size array, and this '
                f'field is a variable-length sequence')
        if length is not None and not -length <= index < length:
            raise SelectorError(f'field path {path!r}: index {index} is outside the array '
                                f'of {length} elements')
        return (index % length if length else index), 1
    parts = text.split(':')
    if len(parts) not in (2, 3) or not all(p.strip() == '' or _INT.match(p.strip())
                                           for p in parts):
        raise SelectorError(f'field path {path!r}: [{text}] is neither an index nor a '
                            f'start:stop[:step] slice')
    start, stop, step = (int(p) if p.strip() else None for p in parts + [''] * (3 - len(parts)))
    if step is not None and step <= 0:
        raise SelectorError(f'field path {path!r}: slice step must be positive')
    if length is None:
        if stop is None or stop < 0 or (start or 0) < 0:
            raise SelectorError(
                f'field path {path!r}: this field is a variable-length sequence, so the '
                f'slice needs a non-negative start and an explicit stop (e.g. [0:3])')
        length_for_range = stop
    else:
        length_for_range = length
    concrete = slice(*slice(start, stop, step).indices(length_for_range))
    size = len(range(concrete.start, concrete.stop, concrete.step))
    if size == 0:
        raise SelectorError(f'field path {path!r}: the slice [{text}] selects nothing')
    return concrete, size


def _fields(fielddefs, msgtype, path):
    if msgtype not in fielddefs:
        raise SelectorError(f'field path {path!r}: no definition of message type {msgtype}')
    return dict(fielddefs[msgtype][1])


def _element_labels(chain, index):
    if isinstance(index, int):
        return (f'{chain}[{index}]',)
    return tuple(f'{chain}[{i}]' for i in range(index.start, index.stop, index.step))


def _expand(fielddefs, msgtype, chain, path):
    """Return the numeric leaves of a nested message, in definition order."""
    leaves = []
    for name, node in _fields(fielddefs, msgtype, path).items():
        sub = f'{chain}.{name}'
        kind, detail = node
        if kind == Nodetype.NAME:
            leaves.extend(_expand(fielddefs, detail, sub, path))
        elif kind == Nodetype.BASE and detail[0] in NUMERIC:
            leaves.append(Leaf(sub, None, 1, (sub,)))
        elif (kind == Nodetype.ARRAY and detail[0][0] == Nodetype.BASE
              and detail[0][1][0] in NUMERIC):
            whole = slice(0, detail[1], 1)
            leaves.append(Leaf(sub, whole, detail[1], _element_labels(sub, whole)))
        else:
            raise SelectorError(
                f'field path {path!r} expands to {sub!r}, which is not numeric (or is a '
                f'variable-length sequence); select the numeric fields you need explicitly')
    return leaves


def _field(fielddefs, msgtype, name, path):
    fields = _fields(fielddefs, msgtype, path)
    if name not in fields:
        raise SelectorError(
            f'field path {path!r}: {msgtype} has no field {name!r}; its fields are '
            f'{", ".join(fields) or "(none)"}')
    return fields[name]


def compile_path(fielddefs, msgtype, path):
    """Return the leaves that `path` selects from `msgtype`, checked against its definition."""
    segments = parse_path(path)
    current = msgtype
    chain = []
    for name, subscript in segments[:-1]:
        kind, detail = _field(fielddefs, current, name, path)
        chain.append(name)
        if kind != Nodetype.NAME or subscript is not None:
            raise SelectorError(
                f'field path {path!r}: {".".join(chain)} is not a message, so it has no '
                f'fields (and arrays of messages cannot be indexed into)')
        current = detail
    name, subscript = segments[-1]
    kind, detail = _field(fielddefs, current, name, path)
    chain.append(name)
    dotted = '.'.join(chain)
    if kind == Nodetype.NAME:
        if subscript is not None:
            raise SelectorError(f'field path {path!r}: {dotted} is a {detail}, not an array')
        return _expand(fielddefs, detail, dotted, path)
    if kind == Nodetype.BASE:
        if detail[0] not in NUMERIC:
            raise SelectorError(f'field path {path!r}: {dotted} is a {detail[0]}, not a number')
        if subscript is not None:
            raise SelectorError(f'field path {path!r}: {dotted} is a scalar, not an array')
        return [Leaf(dotted, None, 1, (dotted,))]
    (element_kind, element), length = detail
    if element_kind != Nodetype.BASE or element[0] not in NUMERIC:
        raise SelectorError(f'field path {path!r}: {dotted} is not an array of numbers')
    fixed = length if kind == Nodetype.ARRAY else None
    if subscript is None:
        if fixed is None:
            raise SelectorError(
                f'field path {path!r}: {dotted} is a variable-length sequence; give the '
                f'elements to use, e.g. {dotted}[0:3] or {dotted}[0]')
        subscript = f'0:{fixed}'
    index, size = _subscript(subscript, fixed, path)
    return [Leaf(dotted, index, size, _element_labels(dotted, index))]


def joint_leaves(fielddefs, msgtype, fields, path_for_errors):
    """Check that `msgtype` has a `name` sequence and numeric arrays `fields` (JointState)."""
    defined = _fields(fielddefs, msgtype, path_for_errors)
    name = defined.get('name')
    if not (name and name[0] == Nodetype.SEQUENCE and name[1][0][1][0] == 'string'):
        raise SelectorError(f'{path_for_errors}: selecting by joint names needs a message with '
                            f'a `name` string sequence (like sensor_msgs/msg/JointState); '
                            f'{msgtype} has none')
    for field in fields:
        node = defined.get(field)
        if not (node and node[0] in (Nodetype.SEQUENCE, Nodetype.ARRAY)
                and node[1][0][0] == Nodetype.BASE and node[1][0][1][0] in NUMERIC):
            numeric = [k for k, v in defined.items()
                       if v[0] in (Nodetype.SEQUENCE, Nodetype.ARRAY)
                       and v[1][0][0] == Nodetype.BASE and v[1][0][1][0] in NUMERIC]
            raise SelectorError(f'{path_for_errors}: {msgtype} has no numeric array {field!r} '
                                f'to select joints from; it has {", ".join(numeric)}')
