"""``fast_init``: the same frozen dataclass, built at the cost of a mutable one.

A frozen dataclass's generated ``__init__`` stores every field with ``object.__setattr__``
(its own ``__setattr__`` refuses assignment), a generic attribute lookup by name per field:
a nine-field record costs about four times what the same mutable one does. The control tick
builds some seventy small frozen records (readings, setpoints, health, decisions, CAN frames)
every tick, so on a slotted frozen dataclass ``fast_init`` replaces the generated ``__init__``
by one with the same signature, defaults, default factories and ``__post_init__`` call that
stores each field through its slot's own setter. Nothing else changes: still frozen (the
class's ``__setattr__`` still refuses), same ``__eq__``, ``__repr__``, ``__hash__``,
``dataclasses.replace``, pickling.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any, TypeVar

__all__ = ["fast_init"]

T = TypeVar("T")

_FACTORY = object()  # marks "use the field's default_factory" in the generated signature


def fast_init(cls: type[T]) -> type[T]:
    """Give a ``@dataclass(frozen=True, slots=True)`` class a slot-setter ``__init__`` (apply on top)."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen or "__slots__" not in cls.__dict__:
        raise TypeError(f"fast_init needs a frozen, slotted dataclass; {cls.__name__} is not one")
    generated = [p.name for p in list(inspect.signature(cls.__init__).parameters.values())[1:]]
    if generated != [f.name for f in dataclasses.fields(cls) if not f.kw_only] + \
            [f.name for f in dataclasses.fields(cls) if f.kw_only]:
        raise TypeError(f"fast_init: {cls.__name__}'s __init__ takes more than its fields (InitVar?)")
    namespace: dict[str, Any] = {"_FACTORY": _FACTORY}
    positional: list[str] = []
    keyword: list[str] = []
    body: list[str] = []
    for f in dataclasses.fields(cls):
        if not f.init:
            raise TypeError(f"fast_init: {cls.__name__}.{f.name} is init=False")
        name = f.name
        namespace[f"_set_{name}"] = getattr(cls, name).__set__
        if f.default is not dataclasses.MISSING:
            namespace[f"_default_{name}"] = f.default
            param = f"{name}=_default_{name}"
        elif f.default_factory is not dataclasses.MISSING:
            namespace[f"_factory_{name}"] = f.default_factory
            param = f"{name}=_FACTORY"
            body.append(f"    if {name} is _FACTORY:\n        {name} = _factory_{name}()")
        else:
            param = name
        (keyword if f.kw_only else positional).append(param)
        body.append(f"    _set_{name}(self, {name})")
    if hasattr(cls, "__post_init__"):
        body.append("    self.__post_init__()")
    signature = ", ".join(["self", *positional, *(["*", *keyword] if keyword else [])])
    exec(f"def __init__({signature}) -> None:\n" + ("\n".join(body) or "    pass"), namespace)  # noqa: S102
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    cls.__init__ = init  # type: ignore[misc]
    return cls
