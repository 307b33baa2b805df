"""Frozen dataclasses built without their generated ``__init__``: the per-tick records' fast path.

A frozen dataclass's ``__init__`` sets each field through ``object.__setattr__`` (~0.25 µs a field),
so the records a control tick makes (its plan, model state, reference, outputs, command: 4 to 13
fields each) cost several µs apiece. :func:`new_frozen` makes the same instance with one dict
update. The instances are as frozen as any other: assigning a field raises.
"""

from __future__ import annotations

from typing import Any, TypeVar

T = TypeVar("T")


def new_frozen(cls: type[T], /, **fields: Any) -> T:
    """The instance ``cls(**fields)`` of the dataclass ``cls`` (frozen or not), given every field
    by name.

    Only for dataclasses without ``__post_init__`` and without ``__slots__`` (nothing is checked
    here: tests/test_tick_kernels.py checks the classes and call sites that use it)."""
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


__all__ = ["new_frozen"]
