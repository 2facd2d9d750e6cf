"""ROS parameters declared with descriptors, so `ros2 param describe NODE NAME` says what a parameter
means, its type and its range, and `NODE --help` prints the same table.

A node lists its parameters once as `Param`s; `declare` declares them all and returns their values.
A value outside its range, or of the wrong type, is refused by rclpy at declaration with a message
naming the parameter (the node runner turns it into a one-line start-up error).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.node import Node
from rclpy.parameter import Parameter

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


@dataclass(frozen=True)
class Param:
    """One parameter: name, default (its Python type is the parameter's type; a list means a string
    array), what it means, and for numbers the allowed [low, high] range."""

    name: str
    default: bool | int | float | str | list[str]
    description: str
    low: float | None = None
    high: float | None = None

    @property
    def type(self) -> int:
        return ParameterType.PARAMETER_STRING_ARRAY if isinstance(self.default, list) else _TYPES[type(self.default)]

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, type=self.type, description=self.description)
        if self.low is not None and self.type == ParameterType.PARAMETER_INTEGER:
            d.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
        elif self.low is not None and self.type == ParameterType.PARAMETER_DOUBLE:
            d.floating_point_range = [FloatingPointRange(from_value=float(self.low), to_value=float(self.high),
                                                         step=0.0)]
        return d

    def usage(self) -> str:
        span = f" [{self.low:g}, {self.high:g}]" if self.low is not None else ""
        return f"  {self.name} ({Parameter.Type(self.type).name.lower()}{span}, default {self.default!r}): " \
               f"{self.description}"


def declare(node: Node, params: Sequence[Param]) -> dict[str, object]:
    """Declare every parameter with its descriptor; return {name: value} (overrides applied)."""
    values: dict[str, object] = {}
    for p in params:
        if p.default == []:  # rclpy would take [] for a byte array: declare the type, read [] while unset
            node.declare_parameter(p.name, Parameter.Type.STRING_ARRAY, p.descriptor())
            values[p.name] = node.get_parameter_or(p.name, Parameter(p.name, Parameter.Type.STRING_ARRAY, [])).value
        else:
            values[p.name] = node.declare_parameter(p.name, p.default, p.descriptor()).value
    return values


def help_text(doc: str, params: Sequence[Param]) -> str:
    """A node's --help: its docstring, then one line per parameter."""
    lines = [doc.strip(), "", "Parameters (--ros-args -p NAME:=VALUE, or --params-file FILE):"]
    return "\n".join(lines + [p.usage() for p in params])
