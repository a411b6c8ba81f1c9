"""Comparing frames field by field (the frame-construction tests share it)."""

from __future__ import annotations

import dataclasses
import math


def same_fields(a: object, b: object) -> None:
    """``a`` is a frame of ``b``'s class with the same field values: the same object, or equal
    and of the same type; a NaN matches a NaN."""
    assert type(a) is type(b)
    for f in dataclasses.fields(b):  # type: ignore[arg-type]
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(vb, float) and math.isnan(vb):
            assert isinstance(va, float) and math.isnan(va), f.name
        else:
            assert va is vb or (va == vb and type(va) is type(vb)), f.name
