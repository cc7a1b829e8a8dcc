"""
Bags + contract -> episodes: resolve topics, decode, vectorise, split, align, check.

Messages are decoded with the typestore built from the bag and vectorised by the contract's
compiled readers, the same ones the live policy node uses (csil_ros.contract.vectorize).
"""

import math
from operator import attrgetter

from csil_ros.contract.schema import ContractError, MessageFeature, normalize_msgtype
from csil_ros.contract.vectorize import CompiledContract, VectorizeError
from csil_ros.importer import align
from csil_ros.importer.episodes import build_episodes
from csil_ros.importer.reader import Bag, BagError
from csil_ros.importer.typestores import build_typestore, CdrDecoder
import numpy as np

_STAMP = attrgetter('header.stamp.sec', 'header.stamp.nanosec')
_PROGRESS_MASK = 4095  # the decode loop reports progress every 4096 messages


def _resolve(bag, contract):
    """Map each contract topic to the bag's topic; name what is missing or mistyped."""
    by_name = {(t if t.startswith('/') else '/' + t): info for t, info in bag.topics.items()}
    roles = {f.topic: f'observation {f.name}' for f in contract.observation
             if isinstance(f, MessageFeature)}
    roles[contract.action.topic] = 'the action'
    if contract.episodes.topic:
        roles[contract.episodes.topic] = 'episode delimiting'
    found = {}
    for topic, msgtype in contract.topics().items():
        info = by_name.get(topic)
        if info is None:
            raise BagError(f'{bag.path}: the contract reads {topic} ({msgtype}) for '
                           f'{roles[topic]}, but the bag has no such topic. The bag has: '
                           f'{bag.describe()}')
        if normalize_msgtype(info.msgtype) != msgtype:
            raise BagError(f'{bag.path}: topic {info.name} has type {info.msgtype} in the bag, '
                           f'but the contract expects {msgtype} (for {roles[topic]})')
        if info.serialization not in ('cdr', 'ros1'):
            raise BagError(f'{bag.path}: topic {info.name} uses serialization format '
                           f'{info.serialization!r}; only CDR (ROS 2) and ROS 1 bags can be read')
        found[topic] = info
    return found


def _read(bag, wanted, progress):
    """Return {bag topic: (times, raws)}, lost spans and damage notes from every file."""
    names = {info.name for info in wanted.values()}
    raw = {name: ([], []) for name in names}
    lost, damage, spans = [], [], []
    for part in bag.read(names, progress):
        first, last = math.inf, -math.inf
        for topic, (times, data) in part.messages.items():
            raw[topic][0].extend(times)
            raw[topic][1].extend(data)
            if times:
                first, last = min(first, min(times)), max(last, max(times))
        spans.append((first, last, part.lost))
        damage += [f'{part.path}: {problem}' for problem in part.problems]
    # Storage files of one recording may overlap in time (or be listed out of order): put each
    # topic in receive-time order, which the recorder defines. A stable sort keeps equal times.
    for times, data in raw.values():
        if any(b < a for a, b in zip(times, times[1:])):
            order = np.argsort(np.asarray(times, dtype=np.int64), kind='stable')
            times[:] = [times[i] for i in order]
            data[:] = [data[i] for i in order]
    # A file lost from some point on (or whole) is bounded by its neighbours' messages.
    for index, (_, _, parts) in enumerate(spans):
        before = max((s[1] for s in spans[:index]), default=-math.inf)
        after = min((s[0] for s in spans[index + 1:]), default=math.inf)
        lost += [(max(a, before) if a == -math.inf else a, min(b, after) if b == math.inf else b)
                 for a, b in parts]
    return raw, lost, damage


def _time_text(ns):
    return f'{ns / 1e9:.3f} s' if math.isfinite(ns) else ('the start' if ns < 0 else 'the end')


def _span_text(span):
    return ' .. '.join(_time_text(t) for t in span)


def _check_counts(bag, wanted, raw, lost, notes, damage):
    """Compare decoded with declared counts: never report success on a silent zero."""
    source = 'metadata.yaml' if bag.kind == 'rosbag2' else 'the storage index'
    decoded, missing = {}, []
    for topic, info in wanted.items():
        count = len(raw[info.name][0])
        decoded[topic] = count
        if count == 0:
            raise BagError(f'{bag.path}: no messages decoded for {topic} ({source} declares '
                           f'{info.declared}); nothing to import from this bag')
        if count < info.declared and not lost:
            raise BagError(f'{bag.path}: decoded {count} of the {info.declared} messages {source} '
                           f'declares for {topic}; the storage is truncated or its index is '
                           f'wrong (re-run with --salvage to import what is intact)')
        if count < info.declared:
            missing.append(f'{topic} {info.declared - count} of {info.declared}')
        elif count > info.declared:
            notes.append(f'{topic}: decoded {count} messages, {source} declares only '
                         f'{info.declared}')
    if lost:
        damage.append(f'{bag.path}: data lost to damage in {", ".join(map(_span_text, lost))}'
                      f'; messages not recovered: {", ".join(missing) or "none counted"}')
    return decoded


class _Decoder:
    """Deserialise a topic's raw messages and vectorise them (the shared contract readers)."""

    def __init__(self, bag, store, salvage, progress=None):
        self.bag, self.salvage, self.store, self.progress = bag, salvage, store, progress
        self.lost = []  # (time, time) of messages that would not decode (salvage)
        self.cdr = {}  # topic -> CdrDecoder, for the padding note

    def _function(self, info):
        name = normalize_msgtype(info.msgtype)
        if self.bag.kind == 'rosbag1':
            return lambda data: self.store.deserialize_ros1(data, name)
        return self.cdr.setdefault(info.name, CdrDecoder(self.store, name))

    def _undecodable(self, info, stamp, err):
        if not self.salvage:
            raise BagError(f'{self.bag.path}: a message on {info.name} at {stamp / 1e9:.3f} s '
                           f'does not decode as {normalize_msgtype(info.msgtype)} '
                           f'({type(err).__name__}: {err})') from None
        self.lost.append((stamp, stamp))

    def messages(self, info, times, raws):
        """Yield (time, message) for the episode topic; undecodable ones are lost or fatal."""
        decode = self._function(info)
        if self.progress:
            self.progress(len(raws))
        for stamp, data in zip(times, raws):
            try:
                yield stamp, decode(data)
            except Exception as err:  # rosbags raises SerdeError, struct and index errors
                self._undecodable(info, stamp, err)

    def streams(self, info, times, raws, vectorizers, header):
        """
        Decode one topic once and vectorise it for each reader: the hot loop of an import.

        Two readers read one topic when the action topic is also observed.
        """
        decode = self._function(info)
        tables = [(vectorizer, np.empty((len(raws), vectorizer.size)), {})
                  for vectorizer in vectorizers]
        stamps = [] if header else times
        progress = self.progress
        for row, (stamp, data) in enumerate(zip(times, raws)):
            if progress and not row & _PROGRESS_MASK:
                progress(min(_PROGRESS_MASK + 1, len(raws) - row))
            try:
                msg = decode(data)
            except Exception as err:  # rosbags raises SerdeError, struct and index errors
                self._undecodable(info, stamp, err)
                if header:
                    stamps.append(stamp)
                for _, values, bad in tables:
                    values[row], bad[row] = np.nan, 'it does not decode'
                continue
            if header:
                sec, nanosec = _STAMP(msg)
                stamps.append(sec * 1_000_000_000 + nanosec)
            for vectorizer, values, bad in tables:
                try:
                    vectorizer(msg, values[row])
                except VectorizeError as err:
                    values[row], bad[row] = np.nan, str(err)
        stamps = np.asarray(stamps, dtype=np.int64)
        if header and len(stamps) and not stamps.any():
            raise BagError(f'{self.bag.path}: every header stamp on {info.name} is zero (its '
                           f'publisher does not set them); use stamps: receive for it')
        return [align.Stream(stamps, values, bad) for _, values, bad in tables]


def _check_header(store, feature):
    fields = dict(store.fielddefs[feature.msgtype][1])
    if feature.stamps == 'header' and 'header' not in fields:
        raise ContractError(f'{feature.name} ({feature.topic}): stamps: header, but '
                            f'{feature.msgtype} has no header; use stamps: receive for it')
    return feature.stamps == 'header'


def _windows(contract, decoder, wanted, raw, action, notes):
    spec = contract.episodes
    if spec.mode == 'bag':
        return [align.Window(-math.inf, math.inf, False, 'episode (whole bag)')]
    if spec.mode == 'gap':
        return align.gap_windows(action.times, spec.gap_s * 1e9)
    info = wanted[spec.topic]
    messages = list(decoder.messages(info, *raw[info.name]))
    getter = attrgetter(spec.field) if spec.field else (lambda msg: msg)
    if spec.mode == 'trigger':
        return align.trigger_windows([t for t, _ in messages])
    values = [(t, getter(msg)) for t, msg in messages]
    if spec.mode == 'flag':
        return align.flag_windows([t for t, _ in values], [bool(v) for _, v in values])
    events = [(t, *align.parse_event(v, spec)) for t, v in values]
    return align.event_windows(events, spec, notes)


def import_bag(path, contract, report, salvage=False, progress=None):
    """Import one bag; return (its episodes as transitions_from_episodes takes them, compiled)."""
    with Bag(path, salvage) as bag:
        if sum(t.declared for t in bag.topics.values()) == 0 and bag.kind == 'rosbag2':
            raise BagError(f'{bag.path} is an empty bag: it declares no messages (topics: '
                           f'{bag.describe()})')
        wanted = _resolve(bag, contract)
        store = build_typestore(bag, list(wanted.values()))
        try:
            compiled = CompiledContract(contract, store.fielddefs)
        except ContractError as err:
            raise ContractError(f'{err} (message definitions from {bag.path})') from None
        if progress is not None:
            progress.reset(total=sum(info.declared for info in wanted.values()))
            progress.set_description(f'{bag.path.name}: reading')
        raw, lost, damage = _read(bag, wanted, None if progress is None else progress.update)
        notes = list(bag.notes)
        decoded = _check_counts(bag, wanted, raw, lost, notes, damage)
        if progress is not None:
            progress.reset(total=sum(decoded.values()))
            progress.set_description(f'{bag.path.name}: decoding')
        decoder = _Decoder(bag, store, salvage, None if progress is None else progress.update)
        readers = {}  # topic -> (feature deciding its time base, [(role, vectorizer)])
        for feature in contract.observation:
            if isinstance(feature, MessageFeature) and feature.topic not in readers:
                readers[feature.topic] = (feature, [(feature.topic,
                                                     compiled.observation_topics[feature.topic])])
        # An observed action topic shares the observation's time base (the contract checks).
        readers.setdefault(contract.action.topic, (contract.action, []))[1].append(
            (None, compiled.action))
        streams, action = {}, None
        for topic, (feature, roles) in readers.items():
            info = wanted[topic]
            made = decoder.streams(info, *raw[info.name], [v for _, v in roles],
                                   _check_header(store, feature))
            for (role, _), stream in zip(roles, made):
                if role is None:
                    action = stream
                else:
                    streams[role] = stream
        windows = _windows(contract, decoder, wanted, raw, action, notes)
        lost += decoder.lost
        notes += [f'{count} messages on {topic} end in more CDR padding than rosbags accepts '
                  f'(Fast-CDR, e.g. rclpy serialize_message, pads empty sequences); decoded '
                  f'with the padding ignored' for topic, count in
                  ((t, d.padded) for t, d in decoder.cdr.items()) if count]
    report.bags.append({'path': str(bag.path), 'kind': bag.kind, 'decoded': decoded})
    report.notes += [n if n.startswith(str(bag.path)) else f'{bag.path}: {n}' for n in notes]
    report.damage += damage
    _note_rate(contract, action, bag.path, report)
    return (build_episodes(contract, compiled, streams, action, windows, lost, bag.path,
                           report), compiled)


def _note_rate(contract, action, path, report):
    if len(action.times) < 3 or not action.sorted:
        return
    interval = float(np.median(np.diff(action.times))) / 1e9
    if interval > 0 and abs(1.0 / interval - contract.control_rate_hz) > (
            0.2 * contract.control_rate_hz):
        report.notes.append(f'{path}: actions on {contract.action.topic} arrive at '
                            f'{1.0 / interval:.3g} Hz (median interval), but the control rate '
                            f'in the contract is {contract.control_rate_hz:g} Hz')
