"""Numbers and booleans as JSON Schema means them, for the request models.

JSON Schema's integer includes 5.0 (a JSON number with no fraction) and excludes true and
"5"; its number excludes both too. Pydantic's lax mode took true as 1 and "5" as 5, and
its strict int refused 5.0, so neither matched what the OpenAPI document says.
"""

from __future__ import annotations

from typing import Annotated, Any

from annotated_types import Ge
from pydantic import BeforeValidator, Strict


def _not_bool_or_text(value: Any) -> Any:
    if isinstance(value, bool | str):
        raise ValueError("Input should be a valid integer")
    return value


Boolean = Annotated[bool, Strict()]  # true and false only: lax mode took 1, 0 and "yes"
Number = Annotated[float, Strict()]  # strict float still takes an int, as JSON does
INTEGER = BeforeValidator(_not_bool_or_text)
Integer = Annotated[int, INTEGER]
# An optional integer's bounds go inside, before INTEGER: a Field(ge=1) on `Integer | None`
# reached the OpenAPI document as an unknown "ge" keyword instead of "minimum" (the fuzz
# run sent -18533 as valid).
PositiveInteger = Annotated[int, Ge(1), INTEGER]
