"""Parameter descriptors shared by every node: help text, read-only, and a range if bounded."""
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor


def describe(text: str, read_only: bool = True, low=None, high=None) -> ParameterDescriptor:
    """Describe a parameter; a float ``low`` gives a FloatingPointRange, an int an IntegerRange."""
    d = ParameterDescriptor(description=text, read_only=read_only)
    if isinstance(low, float):
        d.floating_point_range = [FloatingPointRange(from_value=low, to_value=high, step=0.0)]
    elif isinstance(low, int):
        d.integer_range = [IntegerRange(from_value=low, to_value=high, step=1)]
    return d
