"""
Reading what is intact in a damaged storage file (only with the importer's --salvage flag).

rosbags refuses a truncated MCAP file outright (its footer is missing) and stops at the first
bad chunk or page. Here an MCAP file is walked record by record from its start, keeping every
chunk that decodes and noting the time span of every one that does not; an SQLite file is read
row by row until its pages give out. The caller drops episodes that overlap a lost span.
"""

from dataclasses import dataclass, field
import math
from pathlib import Path
import sqlite3
import struct
import sys
import tempfile

from lz4.frame import decompress as lz4_decompress
from rosbags.interfaces import (Connection, ConnectionExtRosbag2, MessageDefinition,
                                MessageDefinitionFormat)

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

_MAGIC = b'\x89MCAP0\r\n'
_FORMATS = {'ros2msg': MessageDefinitionFormat.MSG, 'ros2idl': MessageDefinitionFormat.IDL,
            'omgidl': MessageDefinitionFormat.IDL}
_DECOMPRESS = {'': lambda data: data, 'zstd': zstd.decompress, 'lz4': lz4_decompress}


@dataclass
class Salvaged:
    """The intact part of one damaged storage file."""

    connections: list  # rosbags Connection per channel / topics-table row found
    messages: list  # (Connection, log time ns, raw bytes) in file order
    lost: list = field(default_factory=list)  # (start ns, end ns) spans whose data are gone
    problems: list = field(default_factory=list)  # what was wrong, for the report


def _string(view, at):
    (size,) = struct.unpack_from('<I', view, at)
    return bytes(view[at + 4:at + 4 + size]).decode(), at + 4 + size


def _connection(cid, topic, schema, encoding):
    name, fmt, text = schema
    return Connection(cid, topic, name, MessageDefinition(fmt, text), '', 0,
                      ConnectionExtRosbag2(encoding, []), None)


class _McapWalk:
    """State of a walk over MCAP records: schemas and channels seen, messages kept."""

    def __init__(self):
        self.schemas, self.channels = {}, {}
        self.result = Salvaged([], [])
        self.footer = False  # an intact file ends with a footer record and the magic

    def records(self, view, base=0):
        """Handle the records in `view`; return the offset where parsing had to stop."""
        at = 0
        while at + 9 <= len(view):
            opcode = view[at]
            (size,) = struct.unpack_from('<Q', view, at + 1)
            body = view[at + 9:at + 9 + size]
            if len(body) < size:
                return at
            try:
                self.record(opcode, body, base + at)
            except (struct.error, UnicodeDecodeError):
                return at
            self.footer = self.footer or opcode == 0x02
            at += 9 + size
        return at

    def record(self, opcode, body, offset):
        if opcode == 0x03:  # schema
            (sid,) = struct.unpack_from('<H', body, 0)
            name, at = _string(body, 2)
            encoding, at = _string(body, at)
            (size,) = struct.unpack_from('<I', body, at)
            text = bytes(body[at + 4:at + 4 + size]).decode()
            self.schemas[sid] = (name, _FORMATS.get(encoding, MessageDefinitionFormat.NONE),
                                 text)
        elif opcode == 0x04:  # channel
            cid, sid = struct.unpack_from('<HH', body, 0)
            topic, at = _string(body, 4)
            encoding, _ = _string(body, at)
            schema = self.schemas.get(sid, ('', MessageDefinitionFormat.NONE, ''))
            self.channels[cid] = _connection(cid, topic, schema, encoding)
            self.result.connections.append(self.channels[cid])
        elif opcode == 0x05:  # message
            cid, _, log_time = struct.unpack_from('<HIQ', body, 0)
            if cid in self.channels:
                self.result.messages.append((self.channels[cid], log_time, bytes(body[22:])))
        elif opcode == 0x06:  # chunk: decode it whole or lose its time span
            start, end, size = struct.unpack_from('<QQQ', body, 0)
            compression, at = _string(body, 28)
            try:
                (length,) = struct.unpack_from('<Q', body, at)
                data = _DECOMPRESS[compression](bytes(body[at + 8:at + 8 + length]))
                if len(data) != size:
                    raise ValueError(f'{len(data)} bytes where the header says {size}')
                keep = len(self.result.messages)
                if self.records(memoryview(data)) != len(data):
                    del self.result.messages[keep:]
                    raise ValueError('a record inside it runs past its end')
            except (KeyError, ValueError, struct.error, zstd.ZstdError, RuntimeError) as err:
                self.result.lost.append((start, end))
                self.result.problems.append(f'chunk at byte {offset} (messages '
                                            f'{start}..{end} ns) is unreadable: {err}')


def salvage_mcap(path):
    """Return the intact chunks of an MCAP file that rosbags cannot read."""
    data = path.read_bytes()
    walk = _McapWalk()
    if not data.startswith(_MAGIC):
        walk.result.lost.append((-math.inf, math.inf))
        walk.result.problems.append('it does not start with the MCAP magic bytes')
        return walk.result
    view = memoryview(data)[len(_MAGIC):]
    stop = walk.records(view)
    if not walk.footer or bytes(view[stop:]) != _MAGIC:
        last = max((t for _, t, _ in walk.result.messages), default=-math.inf)
        walk.result.lost.append((last, math.inf))
        walk.result.problems.append(f'it is cut off or garbled at byte {stop + len(_MAGIC)} of '
                                    f'{len(data)}; everything after that is lost')
    return walk.result


def _openable_copy(path, folder):
    """
    Copy an SQLite file, shortening its header's page count to the pages really there.

    SQLite calls a file whose header promises more pages than it has malformed and will not
    even read its schema; with the count corrected, the pages that exist can be read.
    """
    data = bytearray(path.read_bytes())
    if data.startswith(b'SQLite format 3\x00') and len(data) >= 100:
        (page_size,) = struct.unpack_from('>H', data, 16)
        page_size = 65536 if page_size == 1 else page_size
        pages = len(data) // page_size
        if struct.unpack_from('>I', data, 28)[0] > pages:
            del data[pages * page_size:]
            struct.pack_into('>I', data, 28, pages)
    copy = Path(folder) / path.name
    copy.write_bytes(data)
    return copy


def _read_rows(db, result):
    topics = {row[0]: row[1:] for row in db.execute(
        'SELECT id, name, type, serialization_format FROM topics')}
    try:  # schema 4 and later store the message definitions; older files do not
        definitions = {row[0]: (_FORMATS.get(row[1], MessageDefinitionFormat.NONE), row[2])
                       for row in db.execute('SELECT topic_type, encoding, '
                                             'encoded_message_definition '
                                             'FROM message_definitions')}
    except sqlite3.Error:
        definitions = {}
    connections = {
        cid: _connection(cid, name, (msgtype, *definitions.get(
            msgtype, (MessageDefinitionFormat.NONE, ''))), fmt)
        for cid, (name, msgtype, fmt) in topics.items()}
    result.connections = list(connections.values())
    previous_id, previous_stamp = 0, -math.inf
    try:
        # Row order, not ORDER BY timestamp: the timestamp index may sit on a lost page.
        # Row ids count up from 1, so a jump in them is a span of rows a bad page hid.
        for rid, cid, stamp, data in db.execute(
                'SELECT id, topic_id, timestamp, data FROM messages'):
            if not (isinstance(rid, int) and isinstance(stamp, int) and data is not None):
                continue  # a zeroed or garbled cell; the id jump after it marks the gap
            if rid != previous_id + 1:
                result.lost.append((previous_stamp, stamp))
                result.problems.append(f'rows {previous_id + 1}..{rid - 1} are unreadable')
            previous_id, previous_stamp = rid, stamp
            if cid in connections:
                result.messages.append((connections[cid], stamp, bytes(data)))
    except sqlite3.Error as err:
        result.lost.append((previous_stamp, math.inf))
        result.problems.append(f'reading stopped after row {previous_id}: {err}')


def salvage_sqlite(path):
    """Return the rows of an SQLite storage file that can still be read, in row order."""
    result = Salvaged([], [])
    with tempfile.TemporaryDirectory(prefix='csil_ros_salvage_') as folder:
        try:
            db = sqlite3.connect(f'file:{_openable_copy(path, folder)}?mode=ro', uri=True)
            try:
                _read_rows(db, result)
            finally:
                db.close()
        except sqlite3.Error as err:  # no schema or no topics table: nothing to go by
            result.lost.append((-math.inf, math.inf))
            result.problems.append(f'it cannot be read at all: {err}')
    return result
