"""
Parameter tables of the nodes: one table per node, declared with descriptors and ranges.

A table maps name -> (default, description with unit, (low, high) or None, read_only). The
type of the default is the parameter's type; integer and float parameters carry their range
in the descriptor, so `ros2 param describe` shows it and out-of-range values are refused.
"""

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor


def descriptor(name, default, description, limits, read_only) -> ParameterDescriptor:
    """Return the ParameterDescriptor of one table entry."""
    result = ParameterDescriptor(name=name, description=description, read_only=read_only)
    if isinstance(default, bool) or limits is None:
        return result
    if isinstance(default, float):
        result.floating_point_range = [
            FloatingPointRange(from_value=float(limits[0]), to_value=float(limits[1]), step=0.0)]
    elif isinstance(default, int):
        result.integer_range = [
            IntegerRange(from_value=int(limits[0]), to_value=int(limits[1]), step=1)]
    return result


def declare(node, table: dict) -> dict:
    """Declare every parameter of `table` on `node`; return {name: value} as given."""
    for name, (default, *rest) in table.items():
        node.declare_parameter(name, default, descriptor(name, default, *rest))
    return {name: node.get_parameter(name).value for name in table}


def help_text(table: dict, node_name: str) -> str:
    """Return the parameter list for a program's --help epilog."""
    lines = [f'  {name} (default {default!r}{", read-only" if read_only else ""}): {text}'
             for name, (default, text, _, read_only) in table.items()]
    return '\n'.join([f'ROS parameters (-p name:=value, or --params-file with the key '
                      f'{node_name}:):'] + lines)
