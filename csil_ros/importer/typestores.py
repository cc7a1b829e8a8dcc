"""
Message definitions for decoding a bag: the bag's own where it carries them, else ROS 2 Jazzy's.

A ROS 2 type that Jazzy defines is decoded with Jazzy's definition, unless the bag records a
different type hash for it (then the bag's own definition, which the bytes were written with);
types Jazzy lacks come from the bag, and ROS 1 bags always use their own definitions (ROS 1
headers have a `seq` field, for one). Definitions stored in bags are not always complete: the
rosbag2 test bag `talker.db3` stores `uint8 level` for rcl_interfaces/msg/Log. Only the types
the contract reads are parsed, so a definition rosbags cannot parse on some unrelated topic
(service events in several rosbag2 test bags) does not stop an import, as it stops AnyReader.

CDR from Fast-CDR (rclpy's serialize_message, so any bag written from Python with it) can end
in padding: its size estimate aligns empty sequences of 8-byte numbers, and the buffer keeps
the estimate's length. rosbags' deserialize_cdr allows 3 spare bytes and refuses a JointState
with an empty `effort`. The decoder here runs rosbags' generated deserializer itself and allows
up to 4 bytes per sequence field of the type, which such padding cannot exceed, so a definition
that does not match the bytes is still caught.
"""

import struct

from csil_ros.contract.schema import normalize_msgtype
from csil_ros.importer.reader import BagError
from rosbags.interfaces import MessageDefinitionFormat, Nodetype
from rosbags.serde import SerdeError
from rosbags.typesys import (get_types_from_idl, get_types_from_msg, get_typestore, Stores,
                             TypesysError)

_IDL_SEPARATOR = '=' * 80 + '\n'


def _parse(conn):
    """Return the fielddefs in one connection's embedded definition (msg or idl text)."""
    if conn.msgdef.format == MessageDefinitionFormat.MSG:
        return get_types_from_msg(conn.msgdef.data, conn.msgtype)
    text = conn.msgdef.data
    if not text.startswith(_IDL_SEPARATOR + 'IDL: '):
        return get_types_from_idl(text)
    types = {}
    for part in text.split(_IDL_SEPARATOR)[1:]:
        types.update(get_types_from_idl(part.split('\n', 1)[1]))
    return types


def _references(fielddef):
    """Yield the message types a definition's fields refer to."""
    for _, (kind, detail) in fielddef[1]:
        if kind == Nodetype.NAME:
            yield detail
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) and detail[0][0] == Nodetype.NAME:
            yield detail[0][1]


def _complete(types, fallback, name):
    """Add `name` and what it refers to from `fallback`, keeping definitions already there."""
    pending = [name]
    while pending:
        current = pending.pop()
        if current not in types:
            if current not in fallback:
                return current
            types[current] = fallback[current]
        pending.extend(ref for ref in _references(types[current]) if ref not in types)
    return None


def _from_bag(topic, problems):
    """Return the fielddefs parsed from the first usable definition the topic's bag carries."""
    for conn in topic.connections:
        if conn.msgdef.format == MessageDefinitionFormat.NONE or not conn.msgdef.data:
            continue
        try:
            return _parse(conn)
        except (TypesysError, ValueError, AssertionError, IndexError) as err:
            problems[topic.name] = f'{type(err).__name__}: {" ".join(str(err).split())[:160]}'
    return None


def build_typestore(bag, topics):
    """Return a rosbags typestore that decodes every topic in `topics` (BagTopic objects)."""
    jazzy_store = get_typestore(Stores.ROS2_JAZZY)
    jazzy = jazzy_store.fielddefs
    types, problems = {}, {}
    for topic in topics:
        name = normalize_msgtype(topic.msgtype)
        digest = next((c.digest for c in topic.connections if c.digest), '')
        own = (bag.kind == 'rosbag1' or name not in jazzy
               or (digest.startswith('RIHS01_') and digest != jazzy_store.hash_rihs01(name)))
        parsed = _from_bag(topic, problems) if own else None
        if parsed and name in parsed:
            for key, value in parsed.items():
                types.setdefault(key, value)
            if name in jazzy and bag.kind != 'rosbag1':
                bag.notes.append(f'{topic.name}: the bag records a different type hash for '
                                 f"{name} than ROS 2 Jazzy; decoded with the bag's definition")
        missing = _complete(types, jazzy, name)
        if missing == name:
            why = (f'its embedded definition does not parse ({problems[topic.name]})'
                   if topic.name in problems else 'the bag carries no definition of it')
            raise BagError(f'{bag.path}: topic {topic.name} has type {topic.msgtype}, which is '
                           f'not a ROS 2 Jazzy type, and {why}; old sqlite3 bags (before ROS 2 '
                           f'Iron) store no definitions: re-record or convert it to mcap')
        if missing:
            raise BagError(f'{bag.path}: the definition of {topic.msgtype} uses {missing}, which '
                           f'neither the bag nor ROS 2 Jazzy defines')
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(types)
    except TypesysError as err:
        raise BagError(f'{bag.path}: its message definitions conflict: {err}') from None
    return store


def _sequence_fields(fielddefs, name):
    """Count the sequence fields of a type, nested messages included (padding allowance)."""
    count = 0
    for _, (kind, detail) in fielddefs[name][1]:
        if kind == Nodetype.SEQUENCE:
            count += 1
        elif kind == Nodetype.NAME:
            count += _sequence_fields(fielddefs, detail)
        elif kind == Nodetype.ARRAY and detail[0][0] == Nodetype.NAME:
            count += detail[1] * _sequence_fields(fielddefs, detail[0][1])
    return count


class CdrDecoder:
    """Decode CDR bytes of one type, tolerating Fast-CDR's trailing padding (module docstring)."""

    def __init__(self, store, name):
        """Prepare rosbags' generated deserializer for `name` in `store`."""
        self.store, self.name = store, name
        self.msgdef = store.get_msgdef(name)
        self.slack = 3 + 4 * _sequence_fields(store.fielddefs, name)
        self.padded = 0  # messages with more trailing bytes than rosbags itself accepts

    def __call__(self, raw):
        """Return the message in `raw`; raise SerdeError if the bytes do not fit the type."""
        if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
            raise SerdeError(f'invalid or unsupported CDR encapsulation for {self.name}')
        function = self.msgdef.deserialize_cdr_le if raw[1] else self.msgdef.deserialize_cdr_be
        try:
            message, end = function(raw[4:], 0, self.msgdef.cls, self.store)
        except (struct.error, ValueError, IndexError, UnicodeDecodeError) as err:
            raise SerdeError(f'could not deserialize {self.name}: {err}') from None
        spare = len(raw) - 4 - end
        if spare > self.slack:
            raise SerdeError(f'{spare} bytes are left after a {self.name}; the definition does '
                             f'not match the data')
        self.padded += spare > 3
        return message
