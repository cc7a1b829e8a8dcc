"""
Opening recordings robustly: rosbag2 folders, bare storage files and ROS 1 bags.

A rosbag2 folder's metadata.yaml is only trusted for what it declares (files, formats, message
counts); messages are read from each storage file with rosbags' storage readers. rosbags' folder
reader matches storage topics to metadata topics by their QoS text too, and yields nothing when
the two disagree (several real rosbag2 test bags): reading the files directly avoids that, and
the decoded counts are still compared with metadata.yaml by the caller. Every problem becomes a
BagError whose text names the bag or file and what is wrong.
"""

from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
import re
import shutil
import sys
import tempfile

from csil_ros.importer.salvage import salvage_mcap, salvage_sqlite
from rosbags.interfaces import ConnectionExtRosbag2
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2.metadata import parse_qos
import yaml

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

STORAGE_SUFFIXES = ('.mcap', '.db3')
_PROGRESS_EVERY = 4096  # messages between progress callbacks, to keep the loop lean


class BagError(Exception):
    """A recording that cannot be imported as asked; the text is meant for the user."""


@dataclass
class BagTopic:
    """One topic of a recording."""

    name: str  # topic name as recorded
    msgtype: str  # message type as the bag spells it (old bags: 'pkg/Type')
    declared: int  # message count the bag declares (metadata.yaml, else the storage index)
    serialization: str  # 'cdr' for ROS 2, 'ros1' for ROS 1 bags
    connections: list = field(default_factory=list)  # rosbags connections with definitions


@dataclass
class StorageFile:
    """One storage file of a recording and how it can be read."""

    path: Path  # the file as the user has it (for messages)
    reader: object  # an open rosbags reader, or None when the file is damaged
    salvaged: object = None  # salvage.Salvaged when damaged and --salvage was given
    problem: str = ''  # why it cannot be read normally


@dataclass
class FileRead:
    """Raw messages of the wanted topics from one storage file."""

    path: Path  # the storage file
    messages: dict  # topic -> (log times ns, raw bytes): two lists, in file order
    lost: list  # (start ns, end ns) spans lost to damage; empty for an intact file
    problems: list  # what was wrong with the file, for the report


def _natural(path):
    return [int(part) if part.isdigit() else part for part in re.split(r'(\d+)', path.name)]


class Bag:
    """An opened recording; use as a context manager."""

    def __init__(self, path, salvage=False):
        """Open the recording at `path`; raise BagError if it cannot be read."""
        self.path, self.salvage = Path(path), salvage
        self.topics, self.files, self.notes = {}, [], []
        self.kind, self.message_compression = '', False
        self._stack = ExitStack()
        self._tmp = None  # folder for decompressed copies of file-compressed storage
        try:
            self._open()
        except BaseException:
            self._stack.close()
            raise

    def __enter__(self):
        """Return the open bag."""
        return self

    def __exit__(self, *exc):
        """Close every reader and remove decompressed copies."""
        self._stack.close()
        return False

    def _open(self):
        path = self.path
        if not path.exists():
            raise BagError(f'no such bag: {path}')
        if path.is_file() and path.name == 'metadata.yaml':
            path = self.path = path.parent
        if path.is_dir() and (path / 'metadata.yaml').exists():
            self.kind = 'rosbag2'
            self._open_folder(path)
        elif path.is_dir():
            files = sorted((p for p in path.iterdir() if p.suffix in STORAGE_SUFFIXES),
                           key=_natural)
            if not files:
                raise BagError(f'{path} has no metadata.yaml and no .mcap or .db3 storage '
                               f'files; is it a bag folder?')
            self.kind = 'rosbag2 storage files without metadata.yaml'
            self.notes.append(f'{path} has no metadata.yaml; message counts come from the '
                              f'storage files themselves')
            self._open_storages([(p, p) for p in files], declared_from_storage=True)
        elif path.suffix == '.bag':
            self.kind = 'rosbag1'
            self._open_ros1(path)
        elif path.suffix in STORAGE_SUFFIXES:
            self.kind = 'rosbag2 storage file'
            self._open_storages([(path, path)], declared_from_storage=True)
        else:
            raise BagError(f'{path}: not a bag (expected a rosbag2 folder, a .mcap or .db3 '
                           f'file, or a ROS 1 .bag file)')

    def _metadata(self, folder):
        try:
            info = yaml.safe_load((folder / 'metadata.yaml').read_text())
            return info['rosbag2_bagfile_information']
        except (OSError, yaml.YAMLError, TypeError, KeyError) as err:
            raise BagError(f'{folder}/metadata.yaml is unreadable or not rosbag2 metadata: '
                           f'{err}') from None

    def _open_folder(self, folder):
        meta = self._metadata(folder)
        try:
            version, storage = meta['version'], meta['storage_identifier']
            names = meta['relative_file_paths']
            listed = [(t['topic_metadata'], t['message_count'])
                      for t in meta['topics_with_message_count']]
        except (KeyError, TypeError) as err:
            raise BagError(f'{folder}/metadata.yaml lacks {err}') from None
        if version > 9:
            raise BagError(f'{folder}: rosbag2 metadata version {version} is newer than this '
                           f'importer reads (up to 9)')
        if storage not in ('mcap', 'sqlite3'):
            raise BagError(f'{folder}: storage plugin {storage!r} is not supported (mcap and '
                           f'sqlite3 are)')
        for topic, count in listed:
            self.topics[topic['name']] = BagTopic(
                topic['name'], topic['type'], count, topic.get('serialization_format', ''))
        odd = {t.serialization for t in self.topics.values()} - {'cdr'}
        if odd and all(t.serialization != 'cdr' for t in self.topics.values()):
            raise BagError(
                f'{folder}: unsupported serialization format {", ".join(map(repr, odd))} (every '
                f'topic: {", ".join(self.topics)}); csil_ros reads CDR (ROS 2) and ROS 1 bags')
        mode = (meta.get('compression_mode') or '').lower()
        if mode not in ('', 'none', 'file', 'message') or (
                mode not in ('', 'none') and meta.get('compression_format') != 'zstd'):
            raise BagError(f'{folder}: compression {mode!r}/{meta.get("compression_format")!r} '
                           f'is not supported (zstd file or message compression is)')
        paths = [folder / Path(name).name for name in names]
        missing = [str(p) for p in paths if not p.exists()]
        if missing:
            raise BagError(f'{folder}: metadata.yaml lists storage files that are missing: '
                           f'{", ".join(missing)}')
        self.message_compression = mode == 'message'
        pairs = [(p, self._decompressed(p)) if mode == 'file' else (p, p) for p in paths]
        self._open_storages(pairs, declared_from_storage=False)
        self._note_qos_mismatch(listed)

    def _decompressed(self, path):
        """Return a temporary decompressed copy of a file-compressed storage file."""
        if self._tmp is None:
            self._tmp = Path(self._stack.enter_context(
                tempfile.TemporaryDirectory(prefix='csil_ros_bag_')))
        target = self._tmp / path.stem  # 'x.mcap.zstd' -> 'x.mcap'
        try:
            with path.open('rb') as raw, zstd.open(raw, 'rb') as src, target.open('wb') as dst:
                shutil.copyfileobj(src, dst)
        except (OSError, zstd.ZstdError) as err:
            raise BagError(f'{path}: cannot decompress this zstd storage file: {err}') from None
        return target

    def _open_storages(self, pairs, declared_from_storage):
        for shown, readable in pairs:
            reader = Reader2(readable)
            try:
                reader.open()
            except Exception as err:  # rosbags raises ReaderError, struct and OS errors alike
                self.files.append(self._damaged(shown, readable, err))
                continue
            self._stack.callback(reader.close)
            self.files.append(StorageFile(shown, reader))
            self._add_connections(reader.connections, declared_from_storage)

    def _damaged(self, shown, readable, err):
        problem = f'{type(err).__name__}: {err}'
        if not self.salvage:
            raise BagError(f'storage file {shown} is damaged ({problem}); re-run with --salvage '
                           f'to import the episodes that are intact')
        salvaged = (salvage_mcap if readable.suffix == '.mcap' else salvage_sqlite)(readable)
        self._add_connections(salvaged.connections, declared_from_storage=False)
        return StorageFile(shown, None, salvaged, problem)

    def _add_connections(self, connections, declared_from_storage):
        for conn in connections:
            topic = self.topics.get(conn.topic)
            if topic is None:
                topic = self.topics[conn.topic] = BagTopic(
                    conn.topic, conn.msgtype, 0, conn.ext.serialization_format)
            topic.connections.append(conn)
            if declared_from_storage:
                topic.declared += conn.msgcount

    def _note_qos_mismatch(self, listed):
        for meta, _ in listed:
            conns = self.topics[meta['name']].connections
            try:
                ext = ConnectionExtRosbag2(meta.get('serialization_format', ''),
                                           parse_qos(meta.get('offered_qos_profiles', '')))
            except Exception:  # unparsable QoS text: rosbags could not match it either
                ext = None
            if conns and all(c.ext != ext for c in conns):
                self.notes.append(
                    f'metadata.yaml and the storage file disagree on the QoS of {meta["name"]}; '
                    f"rosbags' folder reader yields 0 messages for such a topic, so its "
                    f'messages were read from the storage files directly')

    def _open_ros1(self, path):
        reader = Reader1(path)
        try:
            reader.open()
        except Exception as err:
            raise BagError(f'ROS 1 bag {path} is damaged or not a bag ({type(err).__name__}: '
                           f'{err})') from None
        self._stack.callback(reader.close)
        self.files.append(StorageFile(path, reader))
        for conn in reader.connections:
            topic = self.topics.setdefault(conn.topic, BagTopic(conn.topic, conn.msgtype, 0,
                                                                'ros1'))
            topic.connections.append(conn)
            topic.declared += conn.msgcount

    def describe(self):
        """Return 'topic (type, N messages)' for every topic, for error messages."""
        if not self.topics:
            return 'no topics at all'
        return '; '.join(f'{t.name} ({t.msgtype}, {t.declared} messages)'
                         for t in sorted(self.topics.values(), key=lambda t: t.name))

    def read(self, wanted, progress=None):
        """Yield one FileRead per storage file with the raw messages of the `wanted` topics."""
        for index, storage in enumerate(self.files):
            if storage.reader is not None:
                self._check_serialization(storage, wanted)
                try:
                    messages = self._read_file(storage, wanted, progress)
                except Exception as err:  # a bad chunk or page shows only while reading
                    if self.kind == 'rosbag1':
                        raise BagError(f'ROS 1 bag {storage.path} is damaged '
                                       f'({type(err).__name__}: {err})') from None
                    storage = self.files[index] = self._damaged(
                        storage.path, Path(storage.reader.path), err)
                else:
                    yield FileRead(storage.path, messages, [], [])
                    continue
            messages = {topic: ([], []) for topic in wanted}
            for conn, stamp, raw in storage.salvaged.messages:
                if conn.topic in messages:
                    messages[conn.topic][0].append(stamp)
                    messages[conn.topic][1].append(raw)
            if progress:
                progress(sum(len(times) for times, _ in messages.values()))
            yield FileRead(storage.path, messages, storage.salvaged.lost,
                           [storage.problem] + storage.salvaged.problems)

    def _check_serialization(self, storage, wanted):
        if self.kind == 'rosbag1':
            return
        for conn in storage.reader.connections:
            if conn.topic in wanted and conn.ext.serialization_format != 'cdr':
                raise BagError(f'{storage.path}: topic {conn.topic} is serialized as '
                               f'{conn.ext.serialization_format!r}; only CDR (ROS 2) can be read')

    def _read_file(self, storage, wanted, progress):
        messages = {topic: ([], []) for topic in wanted}
        conns = [c for c in storage.reader.connections if c.topic in wanted]
        if not conns:
            return messages
        # Plain lists of ints and bytes: no per-message tuple for the garbage collector to scan.
        sinks = {c.id: (messages[c.topic][0].append, messages[c.topic][1].append) for c in conns}
        decompress = zstd.decompress if self.message_compression else None
        count = 0
        for conn, stamp, raw in storage.reader.messages(conns):
            add_time, add_raw = sinks[conn.id]
            add_time(stamp)
            add_raw(decompress(raw) if decompress else raw)
            count += 1
            if progress and count == _PROGRESS_EVERY:
                progress(count)
                count = 0
        if progress and count:
            progress(count)
        return messages
