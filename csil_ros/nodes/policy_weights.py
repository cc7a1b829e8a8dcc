"""
The policy node's weights, received on one thread and parsed on another (no ROS here).

The control path never parses: it takes the newest parsed candidate at its safe point. Bytes
that do not parse, another architecture than the first accepted weights, other sizes than the
contract's, NaN/inf, or a version not newer than the active or waiting one are refused and
counted; the last good policy stays.
"""

import queue
import threading

from csil_ros.core.serialization import policy_from_bytes, policy_info, PolicyFormatError


class WeightsReceiver:
    """Parses received weights on its own thread; `take` hands the newest good ones over."""

    def __init__(self, obs_dim: int, action_dim: int, on_ready, logger):
        """Start the parsing thread; on_ready() is called (from it) when a candidate is ready."""
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.on_ready, self.logger = on_ready, logger
        self.version = 0  # of the active policy (set by take)
        self.refused, self.refusal = 0, ''  # count and the latest reason
        self._lock = threading.Lock()  # guards the candidate, architecture and refusals
        self._candidate = None  # (policy, PolicyInfo) parsed, waiting for the safe point
        self._architecture = None  # of the first accepted weights: later ones must match
        self._received = queue.Queue()  # bytes to parse; None ends the thread
        self._thread = threading.Thread(target=self._parse, name='weights', daemon=True)
        self._thread.start()

    def receive(self, data: bytes):
        """Queue received bytes for parsing (any thread)."""
        self._received.put(data)

    def take(self):
        """Return (policy, PolicyInfo) parsed since the last take, or None; it becomes active."""
        with self._lock:
            candidate, self._candidate = self._candidate, None
            if candidate is not None:
                self.version = candidate[1].version
        return candidate

    def refuse(self, err):
        """Count and log refused weights (any thread)."""
        with self._lock:
            self.refused += 1
            self.refusal = str(err)
            count, version = self.refused, self.version
        self.logger.warning(f'refused weights ({count} so far), keeping version {version}: '
                            f'{err}')

    def status(self):
        """Return (refused count, latest refusal reason)."""
        with self._lock:
            return self.refused, self.refusal

    def close(self):
        """End the parsing thread."""
        self._received.put(None)
        self._thread.join(timeout=10.0)

    def _parse(self):
        while (data := self._received.get()) is not None:
            try:
                info = policy_info(data)
                with self._lock:
                    newest = max(self.version,
                                 self._candidate[1].version if self._candidate else 0)
                    architecture = self._architecture
                if info.version <= newest:
                    raise PolicyFormatError(f'version {info.version} is not newer than {newest}')
                if (info.obs_dim, info.step_action_dim) != (self.obs_dim, self.action_dim):
                    raise PolicyFormatError(
                        f'a policy for {info.obs_dim}-d observations and '
                        f'{info.step_action_dim}-d actions (chunks of {info.chunk}); the '
                        f'contract has {self.obs_dim} and {self.action_dim}')
                policy, info = policy_from_bytes(data, architecture)
            except PolicyFormatError as err:
                self.refuse(err)
                continue
            with self._lock:
                self._architecture = self._architecture or info.architecture()
                self._candidate = (policy, info)
            self.on_ready()
