"""The replay node's durable append-only transition store: plain files and numpy, no ROS."""

from csil_ros.store.segments import StoreCorruption
from csil_ros.store.sequences import RobotSequences, valid_ids
from csil_ros.store.store import (layout_label, RecoveryReport, StoreError, TRANSITION_HEADER,
                                  TransitionStore)

__all__ = ['layout_label', 'RecoveryReport', 'RobotSequences', 'StoreCorruption', 'StoreError',
           'TRANSITION_HEADER', 'TransitionStore', 'valid_ids']
