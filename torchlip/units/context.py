"""Context-dependent labels in HTK triphone notation ``left-centre+right``.

The first unit of a sequence has no left context (``c+r``), the last no right context (``l-c``), a single
unit stays ``c`` (as HTK's ``HLEd TC``). Units in ``skip`` (e.g. short pauses) are left as they are and
are transparent as contexts only if ``transparent=True``.
"""

from __future__ import annotations

from typing import Iterable, Optional, Sequence

__all__ = ["triphones", "parse_triphone"]


def triphones(units: Sequence[str], skip: Iterable[str] = (), transparent: bool = False) -> list[str]:
    """``["sil", "a", "b"] -> ["sil+a", "sil-a+b", "a-b"]``.

    Args:
        units: any unit sequence (phones, visemes, motion units).
        skip: units kept context-free (e.g. ``sp``); with ``transparent=True`` they are also skipped as
            contexts of their neighbours (``a sp b -> a+b sp a-b``).
    """
    skip = set(skip)
    for u in units:
        if "-" in u or "+" in u:
            raise ValueError(f"unit {u!r} contains '-' or '+', which triphone notation reserves")
    ctx = [i for i, u in enumerate(units) if not (transparent and u in skip)]
    where = {i: k for k, i in enumerate(ctx)}
    out = []
    for i, u in enumerate(units):
        if u in skip:
            out.append(u)
            continue
        k = where[i]
        s = u
        if k > 0:
            s = f"{units[ctx[k - 1]]}-{s}"
        if k + 1 < len(ctx):
            s = f"{s}+{units[ctx[k + 1]]}"
        out.append(s)
    return out


def parse_triphone(label: str) -> tuple[Optional[str], str, Optional[str]]:
    """``"a-b+c" -> ("a", "b", "c")``; missing contexts are ``None``."""
    left = None
    right = None
    s = label
    if "-" in s:
        left, s = s.split("-", 1)
    if "+" in s:
        s, right = s.split("+", 1)
    return left, s, right
