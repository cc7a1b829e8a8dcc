"""
A policy as safetensors bytes: weights, architecture, normalisation, version and step.

The architecture includes the action chunk H (PolicyConfig.chunk): a policy whose action_dim
is H * d emits H robot actions per call, which a policy node executes open loop.

These bytes travel on the weights topic and sit in run folders. Loading parses a bounded JSON
header and raw tensors, never code, and refuses bytes whose architecture, names or shapes do not
match what they claim or what the receiver expects, with a message that says what differs.
"""

from dataclasses import dataclass
import hashlib
import json
import struct

from csil_ros.core.chunks import step_action_dim
from csil_ros.core.config import PolicyConfig
from csil_ros.core.formats import check_not_foreign
from csil_ros.core.policies import build_policy
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
import torch

POLICY_FORMAT = 'csil_ros.policy/1'
MAX_POLICY_BYTES = 256 * 1024 * 1024  # cap checked before parsing anything
MAX_HEADER_BYTES = 1024 * 1024


class PolicyFormatError(ValueError):
    """Raised for bytes that are not a valid, matching csil_ros policy."""


@dataclass
class PolicyInfo:
    """What the metadata of serialised policy bytes says."""

    obs_dim: int
    action_dim: int
    config: PolicyConfig
    version: int
    step: int
    sha256: str

    @property
    def chunk(self) -> int:
        """Return the action chunk H: the policy's action holds H robot actions."""
        return self.config.chunk

    @property
    def step_action_dim(self) -> int:
        """Return the robot's action size d (action_dim / H): a policy node sends H of them."""
        return step_action_dim(self.action_dim, self.config.chunk)

    def architecture(self) -> dict:
        """Return the architecture as compared between sender and receiver."""
        return {'obs_dim': self.obs_dim, 'action_dim': self.action_dim,
                'policy': self.config.to_dict()}


def _tensor_digest(tensors: dict) -> str:
    digest = hashlib.sha256()
    for name in sorted(tensors):
        digest.update(name.encode())
        digest.update(tensors[name].detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def policy_to_bytes(policy: torch.nn.Module, version: int, step: int) -> bytes:
    """Serialise a policy built by build_policy."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    metadata = {
        'format': POLICY_FORMAT,
        'architecture': json.dumps({'obs_dim': policy.obs_dim, 'action_dim': policy.action_dim,
                                    'policy': policy.config.to_dict()}, sort_keys=True),
        'version': str(int(version)),
        'step': str(int(step)),
        'sha256': _tensor_digest(tensors),
    }
    return st_save(tensors, metadata=metadata)


def read_policy_metadata(data: bytes) -> dict:
    """Return the metadata of serialised policy bytes after bounds checks."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise PolicyFormatError(f'policy data must be bytes, got {type(data).__name__}')
    if len(data) > MAX_POLICY_BYTES:
        raise PolicyFormatError(f'policy is {len(data)} bytes, above the {MAX_POLICY_BYTES} cap')
    if len(data) < 8:
        raise PolicyFormatError(f'policy data truncated: {len(data)} bytes, no header')
    try:
        check_not_foreign(data, 'policy data')
    except ValueError as err:
        raise PolicyFormatError(str(err)) from None
    (header_len,) = struct.unpack('<Q', bytes(data[:8]))
    if header_len > MAX_HEADER_BYTES or header_len > len(data) - 8:
        raise PolicyFormatError(
            f'policy data truncated or corrupt: header claims {header_len} bytes, '
            f'{len(data) - 8} follow')
    try:
        header = json.loads(bytes(data[8:8 + header_len]))
        metadata = header.get('__metadata__') or {}
    except (ValueError, AttributeError) as err:
        raise PolicyFormatError(f'policy header is not valid JSON: {err}') from None
    if metadata.get('format') != POLICY_FORMAT:
        raise PolicyFormatError(
            f'not a csil_ros policy: format {metadata.get("format")!r}, expected '
            f'{POLICY_FORMAT!r}')
    return metadata


def policy_info(data: bytes) -> PolicyInfo:
    """Return version, step, architecture and hash of policy bytes without loading weights."""
    metadata = read_policy_metadata(data)
    try:
        arch = json.loads(metadata['architecture'])
        info = PolicyInfo(obs_dim=int(arch['obs_dim']), action_dim=int(arch['action_dim']),
                          config=PolicyConfig(**arch['policy']),
                          version=int(metadata['version']), step=int(metadata['step']),
                          sha256=metadata['sha256'])
        step_action_dim(info.action_dim, info.chunk)  # ValueError unless H divides it
        return info
    except (KeyError, TypeError, ValueError) as err:
        raise PolicyFormatError(f'policy metadata incomplete or invalid: {err}') from None


def policy_from_bytes(data: bytes, expected_architecture: dict = None):
    """
    Rebuild a policy from bytes; return (policy, info).

    expected_architecture (PolicyInfo.architecture() of the receiver's policy) makes a
    mismatch an error instead of a silent change of network.
    """
    info = policy_info(data)
    if expected_architecture is not None and info.architecture() != expected_architecture:
        diff = {k: (expected_architecture.get(k), v) for k, v in info.architecture().items()
                if expected_architecture.get(k) != v}
        raise PolicyFormatError(f'policy architecture differs from the expected one '
                                f'(expected, received): {diff}')
    try:
        tensors = st_load(bytes(data))
    except SafetensorError as err:
        raise PolicyFormatError(f'policy tensors unreadable: {err}') from None
    policy = build_policy(info.obs_dim, info.action_dim, info.config)
    wanted = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if wanted != got:
        missing = sorted(set(wanted) - set(got))
        extra = sorted(set(got) - set(wanted))
        shapes = {k: (wanted[k], got[k]) for k in set(wanted) & set(got) if wanted[k] != got[k]}
        raise PolicyFormatError(f'policy tensors do not match the architecture: missing '
                                f'{missing}, unexpected {extra}, shape (expected, got) {shapes}')
    bad = sorted(k for k, v in tensors.items() if not torch.isfinite(v).all())
    if bad:
        raise PolicyFormatError(f'policy tensors contain NaN or inf: {bad}')
    if _tensor_digest(tensors) != info.sha256:
        raise PolicyFormatError('policy tensors do not match their sha256 (corrupted in transit)')
    policy.load_state_dict(tensors)
    policy.eval()
    return policy, info
