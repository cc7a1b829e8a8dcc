"""
Derived features a contract may name: a registry of installed entry points, never free code.

A contract is a file, and nothing from a file is executed: `function: push.fingertip_xy` names
an entry in the `csil_ros.derived_features` entry-point group, which only installed packages can
fill (setup.py: `'push.fingertip_xy = sim_bridge.tasks.push:forward_kinematics'`). A robot's own
package adds its kinematics the same way, in its setup.py.
"""

from importlib.metadata import entry_points

ENTRY_POINT_GROUP = 'csil_ros.derived_features'


def registered_derived_features() -> dict:
    """Return {name: entry point} of every installed derived feature."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def load_derived_feature(name: str):
    """Return the callable registered as name; raise LookupError naming the registered ones."""
    registered = registered_derived_features()
    if name not in registered:
        known = ', '.join(sorted(registered)) or 'none'
        raise LookupError(f'{name!r} is not a registered derived feature (registered: {known}; '
                          f'packages register them in the {ENTRY_POINT_GROUP!r} entry-point '
                          f'group)')
    return registered[name].load()
