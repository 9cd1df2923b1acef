"""ROS parameters declared from a dataclass: one source for defaults, descriptions and ranges."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import MISSING, dataclass
from typing import Any, TypeVar

T = TypeVar("T")


def param(
    default: Any,
    description: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[str, ...] = (),
    live: bool = False,
) -> Any:
    """A dataclass field carrying the ROS parameter description, (optional) range or choices
    of text, and whether it may change while the node runs (live; else read-only)."""
    meta = {"description": description, "range": (lo, hi), "choices": choices, "live": live}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _check_choice(f: dataclasses.Field[Any], value: Any) -> str | None:
    """Why `value` is not one of field f's choices (None: it is, or f has none)."""
    choices = f.metadata.get("choices", ())
    if choices and str(value) not in choices:
        return f"must be one of {' | '.join(choices)}, got {value!r}"
    return None


def declare(node: Any, cls: type[T]) -> T:
    """Declare every field of dataclass `cls` as a node parameter; the values as a `cls`.

    Values come from --ros-args -p / --params-file (rcl parses them); out-of-range values are
    rejected by rcl with a message naming the parameter, values outside a field's choices
    with a ValueError naming it. Fields not marked live are declared read-only.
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
        desc = ParameterDescriptor(
            name=f.name,
            description=f.metadata.get("description", ""),
            read_only=not f.metadata.get("live", False),
        )
        if f.metadata.get("choices"):
            desc.additional_constraints = "one of: " + ", ".join(f.metadata["choices"])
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
        why = _check_choice(f, value)
        if why is not None:
            raise ValueError(f"parameter {f.name} {why}")
        values[f.name] = value
    return cls(**values)


def watch_live(node: Any, cls: type[Any], apply: Callable[[str, Any], None]) -> None:
    """Make the live fields of `cls` (declared by `declare`) take effect at run time.

    An on-set-parameters callback validates every live parameter of a set (rcl has already
    refused read-only ones, wrong types and values out of range) against its choices and, when
    all are valid, calls apply(name, value) for each (text as str, floats as float)
    before the node stores them; one invalid value fails the whole set, naming it.
    """
    from rcl_interfaces.msg import SetParametersResult

    fields = {f.name: f for f in dataclasses.fields(cls) if f.metadata.get("live")}

    def on_set(params: list[Any]) -> Any:
        changes = []
        for p in params:
            f = fields.get(p.name)
            if f is None:
                continue  # not ours (use_sim_time, ...): rcl's checks suffice
            why = _check_choice(f, p.value)
            if why is not None:
                return SetParametersResult(successful=False, reason=f"{p.name} {why}")
            value = p.value
            if isinstance(f.default, str):
                value = str(value)
            elif isinstance(f.default, float):
                value = float(value)
            changes.append((p.name, value))
        for name, value in changes:
            apply(name, value)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)


@dataclass(frozen=True)
class Counters:
    """Named event counters of a node (drops, bad messages, ...), shown in its diagnostics."""

    values: dict[str, int] = dataclasses.field(default_factory=dict)

    def add(self, name: str, n: int = 1) -> None:
        self.values[name] = self.values.get(name, 0) + n

    def __getitem__(self, name: str) -> int:
        return self.values.get(name, 0)
