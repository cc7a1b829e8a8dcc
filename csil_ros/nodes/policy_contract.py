"""What the policy node needs of an interface contract: message classes, names, the label."""

import importlib

from csil_ros.contract.schema import MessageFeature
import numpy as np
from sim_bridge.messages import command_message


def message_class(msgtype: str):
    """Return the rclpy class of 'pkg/msg/Type'."""
    package, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), name)


def relative(topic: str) -> str:
    """Return a contract topic ('/joint_states') as a name in the node's namespace."""
    return topic.lstrip('/')


def command_label(contract) -> str:
    """
    Return the layout label of the command: the commanded joints, separated by commas.

    The action's own joints when the contract names them, else those of the first observation
    feature that reads one joint per action value; '' (an unlabelled command) if none does.
    """
    if contract.action.joints:
        return ','.join(contract.action.joints)
    for feature in contract.observation:
        if isinstance(feature, MessageFeature) and len(feature.joints) == contract.bounds.dim:
            return ','.join(feature.joints)
    return ''


def check_contract(contract, compiled):
    """Refuse contracts the policy node cannot serve, before anything is subscribed."""
    if contract.episodes.mode != 'event':
        raise ValueError(f'contract {contract.name}: the policy node follows episode events '
                         f'(episodes.mode: event), not {contract.episodes.mode!r}')
    if contract.action.msgtype != 'std_msgs/msg/Float64MultiArray':
        raise ValueError(f'contract {contract.name}: the policy node commands '
                         f'std_msgs/msg/Float64MultiArray, not {contract.action.msgtype}')
    probe = np.arange(1.0, contract.bounds.dim + 1.0)
    if not np.array_equal(compiled.action(command_message(probe, '')), probe):
        raise ValueError(f'contract {contract.name}: the action must be the command '
                         f'values in order ({contract.action.fields})')
    for topic, vectorizer in compiled.observation_topics.items():
        if not hasattr(message_class(vectorizer.msgtype)(), 'header'):
            raise ValueError(f'contract {contract.name}: {topic} ({vectorizer.msgtype}) has '
                             'no header stamp to match the topics of one step by')
