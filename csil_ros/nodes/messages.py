"""
Every message of the node suite, and every conversion between messages and arrays: one module.

Topic names, types, QoS and layouts are listed in csil_ros/nodes/README.md; this module is
what that file describes. Only standard messages travel (std_msgs), so any ROS 2 installation
can record and inspect the traffic with its own tools.

Arrays go into message fields as ``array.array`` built from bytes and come out with
``np.frombuffer``: building a sequence field from a Python list costs about 60 times more
(sim_bridge/messages.py has the measurement).
"""

import array
import json

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String, UInt8MultiArray

# Absolute names: one learner and one replay node serve every robot namespace.
WEIGHTS_TOPIC = '/csil/policy_weights'
TRANSITIONS_TOPIC = '/csil/transitions'
REPLAY_STREAM_TOPIC = '/csil/replay/stream'
REPLAY_REQUEST_TOPIC = '/csil/replay/request'
DEMONSTRATIONS_TOPIC = '/csil/replay/demonstrations'
LEARNER_STATUS_TOPIC = '/csil/learner/status'
REPLAY_STATUS_TOPIC = '/csil/replay/status'
# Relative: each policy node reports its own robot's episodes.
EPISODES_TOPIC = 'policy/episodes'
DIAGNOSTICS_TOPIC = '/diagnostics'

# Weights and the demonstration set: the newest value is all that matters, and a node that starts
# (or restarts) late must get it at once without asking, hence TRANSIENT_LOCAL with depth 1.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Transitions and the replay stream: nothing may be lost, but KEEP_ALL can make publish() fail
# (or block) when a reader stalls, which must never happen in the control loop. A deep KEEP_LAST
# history keeps 2000 unacknowledged messages (100 s of a 20 Hz robot, 4 s at 500 Hz) for
# retransmission; sequence numbers make any loss beyond that visible, and the replay stream
# refills gaps on request.
STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# Status and episode reports: small, frequent, the latest matters; a few may queue.
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)

# Episode reports: one per finished episode, and a runner must see every evaluation one. A
# reader that matched the writer only after the writer matched it (discovery is not symmetric)
# misses what was published in between, even RELIABLE; TRANSIENT_LOCAL resends the last
# REPORT_HISTORY to such a reader (and to a monitor started late). VOLATILE readers (the
# learner's log, which must not take old reports again after a restart) match it too.
REPORT_HISTORY = 100
REPORTS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=REPORT_HISTORY,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

# /diagnostics, as every ROS 2 driver publishes it.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)

# Transition flags (the 'flags' column, a bit field).
TERMINAL = 1  # the episode ended in a true terminal state: no bootstrap from next_observation
TRUNCATED = 2  # the episode ended at a time limit (or a reset): bootstrap from next_observation
EVALUATION = 4  # collected by the deterministic (mode) policy of an evaluation episode

# Leading scalar columns of a transition row, in order; then observation, action, next_observation.
TRANSITION_HEADER = ('robot', 'seq', 'episode', 'step', 'policy_version', 'flags')
# The replay stream prepends its own sequence number to each transition row.
STREAM_HEADER = ('replay_seq',) + TRANSITION_HEADER

MAX_WEIGHTS_BYTES = 64 * 1024 * 1024  # checked before parsing (serialization has its own cap)
MAX_ROWS = 4096  # rows per transition message accepted before parsing
MAX_JSON_CHARS = 65536  # characters of a JSON string message accepted before parsing


class LayoutError(ValueError):
    """A transition or stream message whose layout or size does not match the receiver's."""


def row_width(obs_dim: int, action_dim: int, header=TRANSITION_HEADER) -> int:
    """Return the number of float64 columns of one row."""
    return len(header) + 2 * obs_dim + action_dim


def column_label(obs_dim: int, action_dim: int, header=TRANSITION_HEADER) -> str:
    """Return the label of a row layout: names, then sized blocks, e.g. 'observation:16'."""
    return ','.join(header + (f'observation:{obs_dim}', f'action:{action_dim}',
                              f'next_observation:{obs_dim}'))


def rows_message(rows: np.ndarray, obs_dim: int, action_dim: int,
                 header=TRANSITION_HEADER) -> Float64MultiArray:
    """
    Pack (N, width) float64 rows into a Float64MultiArray.

    Layout: dim[0] label 'rows' (size N, stride N * width), dim[1] label from column_label
    (size width, stride width). Integers (sequence numbers, versions) are exact in float64 up
    to 2**53.
    """
    rows = np.ascontiguousarray(rows, dtype=np.float64)
    width = row_width(obs_dim, action_dim, header)
    if rows.ndim != 2 or rows.shape[1] != width:
        raise LayoutError(f'rows of shape {rows.shape}, expected (N, {width})')
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label='rows', size=rows.shape[0], stride=rows.size),
        MultiArrayDimension(label=column_label(obs_dim, action_dim, header), size=width,
                            stride=width)]
    msg.data = array.array('d', rows.tobytes())
    return msg


def rows_from_message(msg: Float64MultiArray, obs_dim: int, action_dim: int,
                      header=TRANSITION_HEADER) -> np.ndarray:
    """Return the (N, width) rows of a message, or raise LayoutError if it is not ours."""
    width = row_width(obs_dim, action_dim, header)
    dims = msg.layout.dim
    expected = column_label(obs_dim, action_dim, header)
    if len(dims) != 2 or dims[1].label != expected:
        got = dims[1].label if len(dims) == 2 else f'{len(dims)} dimensions'
        raise LayoutError(f'layout {got!r}, expected {expected!r}')
    if dims[0].size > MAX_ROWS:
        raise LayoutError(f'{dims[0].size} rows, above the cap of {MAX_ROWS}')
    data = np.frombuffer(msg.data, dtype=np.float64)
    if data.size != dims[0].size * width:
        raise LayoutError(f'{data.size} values for {dims[0].size} rows of {width}')
    return data.reshape(dims[0].size, width)


def split_rows(rows: np.ndarray, obs_dim: int, action_dim: int, header=TRANSITION_HEADER):
    """Return ({header name: (N,) column}, observation, action, next_observation) views."""
    h = len(header)
    columns = {name: rows[:, i] for i, name in enumerate(header)}
    observation = rows[:, h:h + obs_dim]
    action = rows[:, h + obs_dim:h + obs_dim + action_dim]
    next_observation = rows[:, h + obs_dim + action_dim:]
    return columns, observation, action, next_observation


def transition_row(robot: int, seq: int, episode: int, step: int, policy_version: int,
                   flags: int, observation, action, next_observation) -> np.ndarray:
    """Return one transition as a (width,) float64 row."""
    return np.concatenate((np.array([robot, seq, episode, step, policy_version, flags],
                                    dtype=np.float64),
                           np.asarray(observation, dtype=np.float64).ravel(),
                           np.asarray(action, dtype=np.float64).ravel(),
                           np.asarray(next_observation, dtype=np.float64).ravel()))


def bytes_message(data: bytes) -> UInt8MultiArray:
    """Wrap bytes (safetensors policy or demonstration set) in a UInt8MultiArray."""
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='bytes', size=len(data), stride=len(data))]
    msg.data = array.array('B', data)
    return msg


def bytes_from_message(msg: UInt8MultiArray, cap: int = MAX_WEIGHTS_BYTES) -> bytes:
    """Return the bytes of a UInt8MultiArray, refusing more than `cap` before copying."""
    size = len(msg.data)
    if size > cap:
        raise LayoutError(f'{size} bytes, above the cap of {cap}')
    return bytes(msg.data)


def json_message(fields: dict) -> String:
    """Return a String carrying `fields` as JSON (status and episode reports)."""
    return String(data=json.dumps(fields, sort_keys=True))


def json_from_message(msg: String, cap: int = MAX_JSON_CHARS) -> dict:
    """Parse a JSON String message into a dict; raise ValueError if it is not one."""
    if len(msg.data) > cap:
        raise ValueError(f'{len(msg.data)} characters, above the cap of {cap}')
    value = json.loads(msg.data)
    if not isinstance(value, dict):
        raise ValueError(f'expected a JSON object, got {type(value).__name__}')
    return value


def diagnostics_message(stamp_ns: int, name: str, level, text: str, values: dict,
                        hardware_id: str = '') -> DiagnosticArray:
    """
    Return a DiagnosticArray with one status.

    level: DiagnosticStatus.OK, WARN or ERROR; values: {key: value}, each shown with str().
    """
    status = DiagnosticStatus(level=level, name=name, message=text, hardware_id=hardware_id)
    status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    return msg
