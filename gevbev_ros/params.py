"""ROS parameters declared from a dataclass: one source for defaults, descriptions and ranges."""

from __future__ import annotations

import dataclasses
from dataclasses import MISSING, dataclass
from typing import Any, TypeVar

T = TypeVar("T")


def param(
    default: Any, description: str, *, lo: float | None = None, hi: float | None = None
) -> Any:
    """A dataclass field carrying the ROS parameter description and (optional) range."""
    meta = {"description": description, "range": (lo, hi)}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def declare(node: Any, cls: type[T]) -> T:
    """Declare every field of dataclass `cls` as a node parameter; the values as a `cls`.

    Values come from --ros-args -p / --params-file (rcl parses them); out-of-range values are
    rejected by rcl with a message naming the parameter.
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    values = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            default = None
        lo, hi = f.metadata.get("range", (None, None))
        desc = ParameterDescriptor(name=f.name, description=f.metadata.get("description", ""))
        if lo is not None and hi is not None:
            if isinstance(default, bool) or not isinstance(default, int | float):
                pass
            elif isinstance(default, int):
                desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
            else:
                desc.floating_point_range = [
                    FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
                ]
        is_text = isinstance(default, str) or (
            isinstance(default, list) and all(isinstance(v, str) for v in default)
        )
        if is_text:
            # `-p cav_id:=641` arrives as an integer: accept it and read it back as text
            desc.dynamic_typing = True
        node.declare_parameter(f.name, default, desc)
        value = node.get_parameter(f.name).value
        if is_text:
            value = [str(v) for v in value] if isinstance(default, list) else str(value)
        values[f.name] = value
    return cls(**values)


@dataclass(frozen=True)
class Counters:
    """Named event counters of a node (drops, bad messages, ...), shown in its diagnostics."""

    values: dict[str, int] = dataclasses.field(default_factory=dict)

    def add(self, name: str, n: int = 1) -> None:
        self.values[name] = self.values.get(name, 0) + n

    def __getitem__(self, name: str) -> int:
        return self.values.get(name, 0)
