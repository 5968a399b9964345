"""Read-only node parameters declared from a table, refused with the parameter's name.

A node describes its parameters as ``name: (default, description, bounds)``, ``bounds`` a
closed ``(low, high)`` range (integers for an integer parameter) or None, and reads them once
at start. ``declare_read_only`` declares such a table and returns the values. A value rclpy
refuses (out of the range, of another type than the default's) raises ValueError naming the
parameter, with a hint for the usual slip: ``-p rate:=60`` is an integer to YAML, not a double.
"""

from rclpy.exceptions import InvalidParameterTypeException, ParameterException

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor


def read_only_descriptor(description, bounds=None, dynamic_typing=False):
    """A read-only ParameterDescriptor with ``bounds`` as its integer or floating range."""
    descriptor = ParameterDescriptor(description=description, read_only=True,
                                     dynamic_typing=dynamic_typing)
    if bounds is not None:
        low, high = bounds
        if isinstance(low, int) and isinstance(high, int):
            descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
        else:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
    return descriptor


def _type_hint(name, default):
    if isinstance(default, bool):
        return ' (write true or false)'
    if isinstance(default, float):
        return f' (write a double, e.g. {default!r})'
    if isinstance(default, int):
        return f' (write an integer, e.g. {default!r})'
    if isinstance(default, str):
        return f' (write a string; quote one of digits: -p {name}:="\'...\'")'
    return ''


def declare_read_only(node, table, dynamic_typing=()):
    """Declare the parameters of ``table`` on ``node`` read-only; return {name: value}.

    Args:
        node: the rclpy Node.
        table: {name: (default, description, bounds)}, in the order to declare them.
        dynamic_typing: names whose value may be of any type (the node checks it).

    Raises:
        ValueError: 'parameter <name> refused: <rclpy's reason>' for a value rclpy refuses.

    """
    values = {}
    for name, (default, description, bounds) in table.items():
        descriptor = read_only_descriptor(description, bounds, name in dynamic_typing)
        try:
            values[name] = node.declare_parameter(name, default, descriptor).value
        except ParameterException as e:
            detail = str(e)
            if detail.endswith(f': {name}'):        # rclpy appends the name
                detail = detail[:-len(name) - 2]
            if isinstance(e, InvalidParameterTypeException):
                detail += _type_hint(name, default)
            raise ValueError(f'parameter {name} refused: {detail}') from None
    return values
