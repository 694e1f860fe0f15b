"""Validated numpy array fields for pydantic message models.

``Array(dtype, shape, ...)`` returns an ``Annotated[np.ndarray, ...]`` type. Validation is strict
where it matters for a robot: the dtype must be the declared one for arrays that come off the
wire (lists and other numeric arrays built in-process are cast, since the sender controls them),
every fixed dimension must match, the element count is capped (a "huge array" is rejected before
anything allocates from it), and floats must be finite and inside stated bounds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import GetCoreSchemaHandler
from pydantic_core import PydanticCustomError, core_schema

__all__ = ["Array", "ArraySpec", "MAX_ELEMENTS"]

#: default cap on the number of elements of any array field (images set their own)
MAX_ELEMENTS = 1 << 16


@dataclass(frozen=True)
class ArraySpec:
    dtype: str
    shape: tuple[int | None, ...]  # None = any size along that axis
    finite: bool = True
    lo: float | None = None
    hi: float | None = None
    max_elements: int = MAX_ELEMENTS

    def __post_init__(self) -> None:
        object.__setattr__(self, "_dt", np.dtype(self.dtype))
        object.__setattr__(
            self, "_checked", self._dt.kind in "fiu" and (self.finite or self.lo is not None or self.hi is not None)
        )
        # with finite=True the open bounds are the largest finite floats, so +-Inf fails the check
        big = float(np.finfo(np.float64).max) if self.finite else np.inf
        object.__setattr__(self, "_lo", -big if self.lo is None else float(self.lo))
        object.__setattr__(self, "_hi", big if self.hi is None else float(self.hi))

    def validate(self, value: Any, info: Any = None) -> np.ndarray:
        # Runs for every array of every decoded message, mostly with cold caches (a few messages
        # per second): the success path is kept to few, cheap operations.
        want = self._dt
        wire = info is not None and info.context is not None and info.context.get("wire", False)
        if type(value) is np.ndarray:
            arr = value
            if arr.dtype != want:
                if wire:  # on the wire the dtype is part of the contract
                    raise PydanticCustomError(
                        "array_dtype",
                        "dtype {got} where {want} is required",
                        {"got": str(arr.dtype), "want": str(want)},
                    )
                if arr.dtype.kind not in "biuf" or (want.kind in "iu" and arr.dtype.kind == "f"):
                    raise PydanticCustomError(
                        "array_dtype",
                        "dtype {got} where {want} is required",
                        {"got": str(arr.dtype), "want": str(want)},
                    )
                arr = arr.astype(want)
        elif isinstance(value, (list, tuple, np.ndarray)) and not wire:
            try:
                arr = np.asarray(value, dtype=want)
            except (TypeError, ValueError) as exc:
                raise PydanticCustomError("array_type", "not a numeric array: {err}", {"err": str(exc)}) from None
        else:
            raise PydanticCustomError("array_type", "expected an array, got {t}", {"t": type(value).__name__})
        shape = arr.shape
        if len(shape) != len(self.shape):
            raise self._shape_error(shape)
        for g, w in zip(shape, self.shape):
            if w is not None and g != w:
                raise self._shape_error(shape)
        size = arr.size
        if size > self.max_elements:
            raise PydanticCustomError(
                "array_size", "{n} elements exceed the limit of {m}", {"n": size, "m": self.max_elements}
            )
        if size and self._checked:
            lo, hi = self._lo, self._hi
            if size <= 256:
                # a Python loop beats two numpy reductions on small arrays; NaN fails both comparisons
                for x in arr.ravel().tolist():
                    if not (lo <= x <= hi):
                        break
                else:
                    return arr
            mn, mx = arr.min(), arr.max()
            if want.kind == "f" and self.finite and not (np.isfinite(mn) and np.isfinite(mx)):
                raise PydanticCustomError("array_finite", "contains NaN or Inf", {})
            if mn < lo:
                raise PydanticCustomError(
                    "array_bounds", "value {v} below the bound {b}", {"v": float(mn), "b": self.lo}
                )
            if mx > hi:
                raise PydanticCustomError(
                    "array_bounds", "value {v} above the bound {b}", {"v": float(mx), "b": self.hi}
                )
        return arr

    def _shape_error(self, shape: tuple) -> PydanticCustomError:
        return PydanticCustomError(
            "array_shape", "shape {got} where {want} is required", {"got": shape, "want": self._shape_str()}
        )

    def _shape_str(self) -> str:
        return "(" + ", ".join("*" if n is None else str(n) for n in self.shape) + ")"

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.with_info_plain_validator_function(
            self.validate,
            serialization=core_schema.plain_serializer_function_ser_schema(lambda a: a.tolist(), when_used="json"),
        )


def Array(
    dtype: str,
    shape: tuple[int | None, ...],
    *,
    finite: bool = True,
    lo: float | None = None,
    hi: float | None = None,
    max_elements: int = MAX_ELEMENTS,
) -> Any:
    """An ndarray field type with the given dtype and shape (None = free axis)."""
    return Annotated[np.ndarray, ArraySpec(dtype, tuple(shape), finite, lo, hi, max_elements)]
