"""
Message -> vector, the one code path for live rclpy messages (policy node) and bag messages.

A contract is compiled once against message definitions (a rosbags typestore's fielddefs: the
bag's own definitions when importing, the Jazzy store for live use). The compiled readers only
use getattr and numpy on the message, so an rclpy message (array.array and numpy fields) and a
rosbags-deserialized one (numpy fields) give the same numbers. Arrays go through np.asarray,
which wraps array.array and numpy buffers without a Python loop over elements.
"""

from operator import attrgetter

from csil_ros.contract.derived import load_derived_feature
from csil_ros.contract.fieldpaths import compile_path, joint_leaves, SelectorError
from csil_ros.contract.schema import ContractError, MessageFeature
import numpy as np
from rosbags.typesys import get_typestore, Stores

_JOINT_CACHE_LIMIT = 64  # distinct joint-name orders remembered per feature


class VectorizeError(ValueError):
    """A message that does not fit the contract (a joint missing, an array too short)."""


def _scalar_op(chains, offset):
    """Read consecutive scalar leaves with one attrgetter call."""
    getter = attrgetter(*chains)
    end = offset + len(chains)
    if len(chains) == 1:
        def op(msg, out):
            out[offset] = getter(msg)
    else:
        def op(msg, out):
            out[offset:end] = getter(msg)
    return op


def _array_op(leaf, offset, where):
    getter = attrgetter(leaf.chain)
    index = leaf.index
    if isinstance(index, int):
        def op(msg, out):
            value = getter(msg)
            if len(value) <= index:
                raise VectorizeError(f'{where}: {leaf.chain} has {len(value)} values, the '
                                     f'contract reads {leaf.chain}[{index}]')
            out[offset] = value[index]
        return op
    need = index.start + (leaf.size - 1) * index.step + 1  # length that holds the last one
    end = offset + leaf.size

    def op(msg, out):
        values = np.asarray(getter(msg), dtype=np.float64)
        if len(values) < need:
            raise VectorizeError(f'{where}: {leaf.chain} has {len(values)} values, the contract '
                                 f'reads {leaf.labels[0]}..{leaf.labels[-1]}')
        out[offset:end] = values[index]
    return op


class _JointReader:
    """
    Pick named joints from name-indexed arrays, whatever order the message lists them in.

    One reader serves every feature of a topic with the same joint list (positions and
    velocities, say), so the names are matched once per message; the match is remembered per
    name order, and when the message already lists exactly the contract's joints in order the
    arrays are copied without an index.
    """

    def __init__(self, joints, where):
        self.joints, self.where = joints, where
        self.targets = []  # (field name, getter, offset in the topic vector)
        self.cache = {}  # tuple of names -> index array, or None for "already in order"

    def add(self, fields, offset):
        for field in fields:
            self.targets.append((field, attrgetter(field), offset))
            offset += len(self.joints)
        return offset

    def _index(self, names):
        position = {name: i for i, name in enumerate(names)}
        missing = [j for j in self.joints if j not in position]
        if missing:
            raise VectorizeError(f'{self.where}: joint {missing[0]!r} is not in the message (it '
                                 f'names {", ".join(names) or "no joints"})')
        if len(self.cache) >= _JOINT_CACHE_LIMIT:
            self.cache.clear()
        if names == self.joints:
            return None
        return np.array([position[j] for j in self.joints], dtype=np.intp)

    def __call__(self, msg, out):
        names = tuple(msg.name)
        try:
            index = self.cache[names]
        except KeyError:
            index = self.cache[names] = self._index(names)
        count = len(self.joints)
        for field, get, offset in self.targets:
            values = np.asarray(get(msg), dtype=np.float64)
            if len(values) != len(names):
                raise VectorizeError(f'{self.where}: {field} has {len(values)} values for '
                                     f'{len(names)} joint names')
            out[offset:offset + count] = values if index is None else values[index]


class TopicVectorizer:
    """All contract features read from one topic: message -> 1-D float64 vector."""

    def __init__(self, topic, msgtype, features, fielddefs):
        """Compile `features` (MessageFeature, all on `topic`) against the type definitions."""
        self.topic, self.msgtype = topic, msgtype
        self.slices, self.labels, self._ops = {}, [], []
        joint_readers = {}  # joint list -> the _JointReader shared by its features
        scale, low, high, offset = [], [], [], 0
        for feature in features:
            where = f'{feature.name} ({topic}, {msgtype})'
            start = offset
            try:
                if feature.joints:
                    joint_leaves(fielddefs, msgtype, feature.fields, where)
                    if feature.joints not in joint_readers:
                        joint_readers[feature.joints] = _JointReader(feature.joints, where)
                        self._ops.append(joint_readers[feature.joints])
                    offset = joint_readers[feature.joints].add(feature.fields, offset)
                    self.labels += [f'{feature.name}/{f}.{j}' for f in feature.fields
                                    for j in feature.joints]
                else:
                    offset = self._compile_paths(feature, fielddefs, offset, where)
            except SelectorError as err:
                raise ContractError(f'{where}: {err}') from None
            size = offset - start
            if feature.scale and len(feature.scale) not in (1, size):
                raise ContractError(f'{where}: scale has {len(feature.scale)} factors for '
                                    f'{size} values')
            scale.extend(np.broadcast_to(feature.scale or (1.0,), size))
            low.extend([feature.clip[0] if feature.clip else -np.inf] * size)
            high.extend([feature.clip[1] if feature.clip else np.inf] * size)
            self.slices[feature.name] = slice(start, offset)
        self.size = offset
        scale = np.asarray(scale, dtype=np.float64)
        self._scale = None if np.all(scale == 1.0) else scale
        self._clip = (np.asarray(low), np.asarray(high)) if np.isfinite(low + high).any() else None

    def _compile_paths(self, feature, fielddefs, offset, where):
        leaves = [leaf for path in feature.fields
                  for leaf in compile_path(fielddefs, feature.msgtype, path)]
        pending = []  # consecutive scalar chains, read together
        for leaf in leaves:
            self.labels += [f'{feature.name}/{label}' for label in leaf.labels]
            if leaf.index is None:
                pending.append(leaf.chain)
                continue
            if pending:
                self._ops.append(_scalar_op(pending, offset))
                offset, pending = offset + len(pending), []
            self._ops.append(_array_op(leaf, offset, where))
            offset += leaf.size
        if pending:
            self._ops.append(_scalar_op(pending, offset))
            offset += len(pending)
        return offset

    def __call__(self, msg, out=None):
        """
        Return this topic's values from one message (rclpy, rosbags or any attributes).

        `out`, a float64 row of this vectorizer's size, is filled instead of a new array (the
        importer writes straight into its per-topic matrix).
        """
        if out is None:
            out = np.empty(self.size, dtype=np.float64)
        for op in self._ops:
            op(msg, out)
        if self._scale is not None:
            out *= self._scale
        if self._clip is not None:
            np.clip(out, *self._clip, out=out)
        return out


def _load_function(feature):
    try:
        function = load_derived_feature(feature.function)
    except (LookupError, ImportError, AttributeError) as err:
        raise ContractError(f'derived feature {feature.name}: cannot load {feature.function}: '
                            f'{err}') from None
    if not callable(function):
        raise ContractError(f'derived feature {feature.name}: {feature.function} is not callable')
    return function


class CompiledContract:
    """A contract bound to message definitions: per-topic readers and the observation layout."""

    def __init__(self, contract, fielddefs):
        """Compile every topic of `contract`; raise ContractError if a field does not fit."""
        self.contract = contract
        by_topic = {}
        for feature in contract.observation:
            if isinstance(feature, MessageFeature):
                by_topic.setdefault(feature.topic, []).append(feature)
        self.observation_topics = {
            topic: TopicVectorizer(topic, feats[0].msgtype, feats, fielddefs)
            for topic, feats in by_topic.items()}
        action = contract.action
        self.action = TopicVectorizer(action.topic, action.msgtype, [action], fielddefs)
        if self.action.size != contract.bounds.dim:
            raise ContractError(f'action ({action.topic}) selects {self.action.size} values but '
                                f'low/high give {contract.bounds.dim} bounds')
        self._plan, self.labels, sizes = [], [], {}
        for feature in contract.observation:
            if isinstance(feature, MessageFeature):
                vectorizer = self.observation_topics[feature.topic]
                part = vectorizer.slices[feature.name]
                self._plan.append((feature.name, 'topic', (feature.topic, part)))
                self.labels += vectorizer.labels[part]
                sizes[feature.name] = part.stop - part.start
                continue
            size = self._derived_size(feature, sizes)
            function = _load_function(feature) if feature.function else None
            self._plan.append((feature.name, 'derived', (feature, function)))
            self.labels += [f'{feature.name}[{i}]' for i in range(size)]
            sizes[feature.name] = size
        self.size = len(self.labels)

    @staticmethod
    def _derived_size(feature, sizes):
        if feature.function:
            return feature.size
        first, second = (sizes[name] for name in feature.inputs)
        if first != second:
            raise ContractError(f'derived feature {feature.name}: {feature.inputs[0]} has '
                                f'{first} values and {feature.inputs[1]} has {second}')
        return first

    def assemble(self, columns):
        """
        Build observations from per-topic vectors.

        `columns` maps each observation topic to an (N, topic size) array of its aligned
        vectors; the result is (N, observation size) float64. The live path passes N = 1.
        """
        parts = {}
        for name, kind, detail in self._plan:
            if kind == 'topic':
                topic, part = detail
                parts[name] = np.asarray(columns[topic], dtype=np.float64)[:, part]
                continue
            feature, function = detail
            inputs = [parts[n] for n in feature.inputs]
            if function is None:
                parts[name] = inputs[0] - inputs[1]
                continue
            try:
                rows = [np.asarray(function(*(x[i] for x in inputs)), dtype=np.float64).ravel()
                        for i in range(len(inputs[0]))]
            except Exception as err:  # the contract's own code; report it, not a traceback
                raise ContractError(f'derived feature {name}: {feature.function} failed: '
                                    f'{type(err).__name__}: {err}') from None
            if rows and rows[0].size != feature.size:
                raise ContractError(f'derived feature {name}: {feature.function} returned '
                                    f'{rows[0].size} values, the contract says size '
                                    f'{feature.size}')
            parts[name] = np.stack(rows) if rows else np.zeros((0, feature.size))
        return np.concatenate([parts[name] for name, _, _ in self._plan], axis=1)

    def unit_action(self, physical):
        """Map physical actions (..., action size) to the policy's [-1, 1] (clipped)."""
        return self.contract.bounds.to_unit(physical)


class LiveObservation:
    """The latest message per observation topic, assembled on demand (the policy node side)."""

    def __init__(self, compiled):
        """Wrap a CompiledContract; nothing is observed until every topic has a message."""
        self.compiled = compiled
        self._latest = {}

    def update(self, topic, msg):
        """Vectorise a message that arrived on an observation topic (sample-and-hold)."""
        self._latest[topic] = self.compiled.observation_topics[topic](msg)

    def ready(self):
        """Return True once every observation topic has delivered a message."""
        return len(self._latest) == len(self.compiled.observation_topics)

    def observation(self):
        """Return the current observation as float32, or raise if a topic is still silent."""
        silent = sorted(set(self.compiled.observation_topics) - set(self._latest))
        if silent:
            raise VectorizeError(f'no message yet on {", ".join(silent)}')
        columns = {topic: vector[None] for topic, vector in self._latest.items()}
        return self.compiled.assemble(columns)[0].astype(np.float32)


def compile_contract(contract, fielddefs=None):
    """Compile against `fielddefs`, by default the ROS 2 Jazzy message definitions."""
    if fielddefs is None:
        fielddefs = get_typestore(Stores.ROS2_JAZZY).fielddefs
    return CompiledContract(contract, fielddefs)
