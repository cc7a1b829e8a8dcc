"""
The interface contract: which topics and fields make the observation and the action of one task.

A YAML file (ROS parameters cannot hold lists of records, so parameter files point at it). It is
validated when loaded; every error names the file and the key path (`observation[2].field`).
The format is documented in config/contracts/README.md.
"""

from dataclasses import dataclass
from pathlib import Path

from csil_ros.contract.validation import ContractError, Section
from csil_ros.core.spaces import ActionBounds
import yaml

CONTRACT_FORMAT = 'csil_ros.contract/1'
RULES = ('hold', 'nearest', 'drop')
STAMPS = ('receive', 'header')
EPISODE_MODES = ('event', 'flag', 'trigger', 'gap', 'bag')


@dataclass(frozen=True)
class MessageFeature:
    """Numbers read from one topic's messages (an observation part or the action)."""

    name: str  # unique label; the observation layout and the summary use it
    topic: str  # absolute topic name ('/joint_states'); a relative name gets a leading '/'
    msgtype: str  # 'pkg/msg/Type'
    fields: tuple  # dotted paths; with joints: the JointState arrays (position, velocity, ...)
    joints: tuple  # joint names in output order; empty: plain field paths
    scale: tuple  # one factor for all values, or one per value; empty: unscaled
    clip: tuple  # (low, high) every value is clipped to, after scaling; empty: unclipped
    stamps: str  # 'receive' (bag time) or 'header' (header.stamp) places messages in time
    rule: str  # alignment rule for this topic (default: the contract's); unused for the action
    tolerance_s: float  # its tolerance for 'nearest' and 'drop'


@dataclass(frozen=True)
class DerivedFeature:
    """Numbers computed from earlier features, for what no topic carries (e.g. kinematics)."""

    name: str  # unique label in the layout
    inputs: tuple  # names of the features it is computed from
    function: str  # registered derived feature (derived.py); '' means inputs[0] - inputs[1]
    size: int  # number of values the function returns; 0 for a difference (the inputs' size)


@dataclass(frozen=True)
class Alignment:
    """How samples of other topics are matched to each action's time."""

    rule: str  # 'hold': latest at or before; 'nearest': closest within tolerance; 'drop': hold
    #            but only if no older than tolerance (otherwise the step is dropped)
    tolerance_s: float  # window of 'nearest' and 'drop', in seconds
    stamps: str  # default time base of every topic: 'receive' or 'header'


@dataclass(frozen=True)
class Episodes:
    """How a recording splits into episodes."""

    mode: str  # 'event', 'flag' (true while running), 'trigger' (each message starts one),
    #            'gap' (a pause in the actions), 'bag' (one episode per bag)
    topic: str  # event/flag/trigger topic; '' for gap and bag
    msgtype: str  # its message type; '' for gap and bag
    field: str  # field holding the event text/JSON or the flag; '' means the message itself
    gap_s: float  # 'gap': a pause longer than this between actions starts a new episode
    event_key: str  # JSON key with the event name ('event')
    start_value: str  # event name that opens an episode ('start')
    end_value: str  # event name that closes one ('end')
    terminal_key: str  # JSON key that is true when the episode reached a terminal state
    min_steps: int  # shorter episodes are dropped (and reported)


@dataclass(frozen=True)
class Contract:
    """A validated contract; `raw` is the mapping as written, stored with imported data."""

    name: str  # task or robot name, for messages and metadata
    control_rate_hz: float  # the policy's step rate; also places the final observation
    alignment: Alignment  # how topics are matched in time
    observation: tuple  # MessageFeature and DerivedFeature in layout order
    action: MessageFeature  # the command topic and the fields that form the action
    bounds: ActionBounds  # physical action limits, mapped to [-1, 1]
    episodes: Episodes  # how episodes are delimited
    source: str  # where it was loaded from, for error messages
    raw: dict  # validated input mapping (JSON-serialisable)

    def topics(self):
        """Return {topic: msgtype} of every topic the contract reads."""
        found = {f.topic: f.msgtype for f in self.observation if isinstance(f, MessageFeature)}
        found[self.action.topic] = self.action.msgtype
        if self.episodes.topic:
            found[self.episodes.topic] = self.episodes.msgtype
        return found


def _topic(section, key='topic', default=...):
    name = section.get(key, (str,), default, check=lambda v: v.strip() and ' ' not in v)
    return name if not name or name.startswith('/') else '/' + name


def normalize_msgtype(name):
    """Return 'pkg/msg/Type' for 'pkg/Type' (ROS 1 and old rosbag2 spelling); else unchanged."""
    parts = name.split('/')
    return '/'.join([parts[0], 'msg', parts[1]]) if len(parts) == 2 else name


def _msgtype(section, key='type', default=...):
    value = section.get(key, (str,), default)
    if not value:
        return value
    parts = normalize_msgtype(value).split('/')
    # srv and action: service and action event topics carry pkg/srv/Name_Event and the like.
    if len(parts) != 3 or parts[1] not in ('msg', 'srv', 'action') or not all(parts):
        section.fail(f'must be a message type like sensor_msgs/msg/JointState, got {value!r}', key)
    return '/'.join(parts)


def _message_feature(section, name, alignment, observed=True):
    has_field, has_fields = 'field' in section.value, 'fields' in section.value
    if has_field == has_fields:
        section.fail('needs exactly one of `field` (one path) or `fields` (a list of paths)')
    fields = section.strings('field' if has_field else 'fields')
    joints = section.strings('joints', ())
    scale = section.numbers('scale', ())
    # Only observations are clipped (an action saturates at its bounds) and aligned (the
    # action's own messages are the steps): the action's Section rejects these keys as unknown.
    clip = section.numbers('clip', ()) if observed else ()
    if clip and not (len(clip) == 2 and clip[0] < clip[1]):
        section.fail(f'must be [low, high] with low < high, got {list(clip)}', 'clip')
    rule = section.choice('rule', RULES, alignment.rule) if observed else alignment.rule
    tolerance = (float(section.get('tolerance_s', (int, float), alignment.tolerance_s,
                                   check=lambda v: v > 0)) if observed
                 else alignment.tolerance_s)
    return MessageFeature(name=name, topic=_topic(section), msgtype=_msgtype(section),
                          fields=fields, joints=joints, scale=scale, clip=clip,
                          stamps=section.choice('stamps', STAMPS, alignment.stamps),
                          rule=rule, tolerance_s=tolerance)


def _observation(items, source, alignment):
    if not isinstance(items, list) or not items:
        raise ContractError(f'contract {source}: observation: must be a non-empty list of '
                            f'features')
    features, names = [], set()
    for index, item in enumerate(items):
        section = Section(item, f'observation[{index}]', source)
        name = section.get('name', (str,), check=str.isidentifier,
                           hint=' (a Python-identifier-like label such as joint_position)')
        if name in names:
            section.fail(f'duplicate feature name {name!r}', 'name')
        kinds = [k for k in ('topic', 'difference', 'function') if k in section.value]
        if len(kinds) != 1:
            section.fail('needs exactly one of `topic` (read a message), `difference: [a, b]` '
                         'or `function: <registered name>` (computed from other features)')
        if kinds[0] == 'topic':
            feature = _message_feature(section, name, alignment)
        elif kinds[0] == 'difference':
            inputs = section.strings('difference')
            if len(inputs) != 2:
                section.fail('must name exactly two features [a, b] (gives a - b)', 'difference')
            feature = DerivedFeature(name, inputs, '', 0)
        else:
            function = section.get('function', (str,), check=lambda v: v and ':' not in v,
                                   hint=' (expected a registered derived-feature name such as '
                                        'push.fingertip_xy, not module:callable)')
            feature = DerivedFeature(name, section.strings('inputs'), function,
                                     section.get('size', (int,), check=lambda v: v > 0))
        if isinstance(feature, DerivedFeature):
            for used in feature.inputs:
                if used not in names:
                    section.fail(f'uses {used!r}, which is not a feature listed before it')
        section.finish()
        names.add(name)
        features.append(feature)
    return tuple(features)


def _episodes(section, rate):
    mode = section.choice('mode', EPISODE_MODES)
    needs_topic = mode in ('event', 'flag', 'trigger')
    topic = _topic(section, default=... if needs_topic else '')
    msgtype = _msgtype(section, default=... if needs_topic else '')
    if topic and not needs_topic:
        section.fail(f'mode {mode!r} reads no topic', 'topic')
    if 'gap_s' in section.value and mode != 'gap':
        section.fail(f'only mode gap takes a gap_s, this is mode {mode!r}', 'gap_s')
    default_field = 'data' if mode in ('event', 'flag') else ''
    episodes = Episodes(
        mode=mode, topic=topic, msgtype=msgtype,
        field=section.get('field', (str,), default_field),
        gap_s=section.get('gap_s', (int, float), 0.0 if mode != 'gap' else ...,
                          check=lambda v: v > 1.0 / rate,
                          hint=f' (must exceed the control period {1.0 / rate:g} s)'),
        event_key=section.get('event_key', (str,), 'event'),
        start_value=section.get('start_value', (str,), 'start'),
        end_value=section.get('end_value', (str,), 'end'),
        terminal_key=section.get('terminal_key', (str,), 'terminated'),
        min_steps=section.get('min_steps', (int,), 1, check=lambda v: v >= 1))
    section.finish()
    return episodes


def contract_from_dict(raw, source='<dict>'):
    """Validate a contract mapping (as parsed from YAML) and return a Contract."""
    top = Section(raw, '', source)
    if top.get('format', (str,), CONTRACT_FORMAT) != CONTRACT_FORMAT:
        top.fail(f'unsupported format {raw["format"]!r}; this csil_ros reads {CONTRACT_FORMAT}',
                 'format')
    name = top.get('name', (str,), 'unnamed')
    rate = float(top.get('control_rate_hz', (int, float), check=lambda v: v > 0))
    top.used.update({'alignment', 'observation', 'action', 'episodes'})
    align = Section(raw.get('alignment', {}), 'alignment', source)
    alignment = Alignment(
        rule=align.choice('rule', RULES, 'hold'),
        tolerance_s=float(align.get('tolerance_s', (int, float), 0.5 / rate,
                                    check=lambda v: v > 0)),
        stamps=align.choice('stamps', STAMPS, 'receive'))
    align.finish()
    observation = _observation(raw.get('observation'), source, alignment)
    if 'action' not in raw:
        top.fail('is required', 'action')
    act = Section(raw['action'], 'action', source)
    action = _message_feature(act, 'action', alignment, observed=False)
    low, high = act.numbers('low'), act.numbers('high')
    try:
        bounds = ActionBounds(low=low, high=high)
    except ValueError as err:
        act.fail(str(err), 'low/high')
    act.finish()
    if 'episodes' not in raw:
        top.fail('is required (mode: event, flag, trigger, gap or bag)', 'episodes')
    episodes = _episodes(Section(raw['episodes'], 'episodes', source), rate)
    top.finish()
    contract = Contract(name, rate, alignment, observation, action, bounds, episodes, source,
                        raw)
    seen = {}
    features = [f for f in observation if isinstance(f, MessageFeature)] + [action]
    for feature in features:
        if seen.setdefault(feature.topic, feature).msgtype != feature.msgtype:
            raise ContractError(f'contract {source}: topic {feature.topic} is declared as '
                                f'{seen[feature.topic].msgtype} and as {feature.msgtype}')
        first = seen[feature.topic]
        # The action is never aligned, so only its time base has to agree with an observation.
        compared = 1 if feature is action else 3
        if (first.stamps, first.rule, first.tolerance_s)[:compared] != (
                feature.stamps, feature.rule, feature.tolerance_s)[:compared]:
            raise ContractError(f'contract {source}: features {first.name} and {feature.name} '
                                f'read topic {feature.topic} with different stamps, rule or '
                                f'tolerance_s; one topic is aligned one way')
    return contract


def load_contract(path):
    """Read and validate a contract YAML file."""
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as err:
        raise ContractError(f'cannot read contract {path}: {err.strerror or err}') from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ContractError(f'contract {path} is not valid YAML: {err}') from None
    return contract_from_dict(raw, str(path))
