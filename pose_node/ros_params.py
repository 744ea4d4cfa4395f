"""pose_node's parameter table (params.py) declared on an rclpy node: descriptors, and integers for doubles.

`-p max_sigma:=1` and `ros2 param set ... max_sigma 1` arrive as integers; for a double parameter
that is what the user meant, so they are taken as 1.0 rather than refused.
"""

from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.parameter import Parameter

from .params import BY_NAME, PARAMS, Param, check_value

_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}


def descriptor(p: Param) -> ParameterDescriptor:
    d = ParameterDescriptor(name=p.name, type=_TYPES[type(p.default)], description=p.description, read_only=p.read_only)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    if p.range is not None and isinstance(p.default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(p.range[0]), to_value=float(p.range[1]))]
    elif p.range is not None and isinstance(p.default, int):
        d.integer_range = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    return d


def as_double(prm: Parameter) -> Parameter:
    """``prm`` as a double when it is an integer for one of the table's double parameters."""
    spec = BY_NAME.get(prm.name)
    if spec is not None and isinstance(spec.default, float) and prm.type_ == Parameter.Type.INTEGER:
        return Parameter(prm.name, Parameter.Type.DOUBLE, float(prm.value))
    return prm


def declare_all(node) -> None:
    """Declare every parameter of the table on ``node``; ValueError names a bad override and what it needs.

    rclpy has no public accessor for a node's overrides (``-p``, params files, ``parameter_overrides=``)
    before they are declared, so integers for doubles are converted in its ``_parameter_overrides``.
    """
    overrides = getattr(node, "_parameter_overrides", {})
    for name, o in list(overrides.items()):
        overrides[name] = as_double(o)
    for p in PARAMS:
        try:
            node.declare_parameter(p.name, p.default, descriptor(p))
        except Exception as exc:  # type/range errors of overrides from -p or a params file
            raise ValueError(
                f"parameter {p.name!r}: {exc}. Expected a {type(p.default).__name__}"
                + (f" in [{p.range[0]}, {p.range[1]}]" if p.range else "")
                + (" (write 1.0, not 1, for a double)" if isinstance(p.default, float) else "")
            ) from exc
        reason = check_value(p.name, node.get_parameter(p.name).value)
        if reason:
            raise ValueError(f"parameter {reason}")
