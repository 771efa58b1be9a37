"""Zenoh key expressions as plain strings: checking them and matching a concrete key against one.

Pure functions, shared by the fault plans (which select links by key expression) and by the
transport (common/bus.py), which must match keys exactly as Zenoh does: ``*`` is exactly one
chunk, ``**`` zero or more, and no chunk is empty.
"""

from __future__ import annotations


def check_key_expr(expr: str) -> str:
    """expr itself if it is a canonical Zenoh key expression we support, else ValueError."""
    if not isinstance(expr, str) or not expr:
        raise ValueError(f"key expression must be a non-empty str, got {expr!r}")
    chunks = expr.split("/")
    for i, c in enumerate(chunks):
        if not c:
            raise ValueError(f"empty chunk or leading/trailing '/' in {expr!r}")
        if "#" in c or "?" in c or "$" in c:
            raise ValueError(f"'#', '?' and '$' are not allowed in {expr!r}")
        if "*" in c and c not in ("*", "**"):
            raise ValueError(f"'*' must be a whole chunk ('*' or '**') in {expr!r}")
        if c == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
            raise ValueError(f"non-canonical {expr!r}: write '**' for '**/**', '*/**' for '**/*'")
    return expr


def check_key(key: str) -> str:
    """key itself if it is a concrete key (a key expression without wildcards), else ValueError."""
    check_key_expr(key)
    if "*" in key:
        raise ValueError(f"a concrete key is needed here, got the wildcard expression {key!r}")
    return key


def includes(expr: str, key: str) -> bool:
    """True if the key expression ``expr`` matches the concrete key ``key`` (both pre-checked).

    ``*`` matches exactly one chunk, ``**`` zero or more chunks.
    """
    return _match(expr.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    n = len(pat)

    def closure(states: set[int]) -> set[int]:
        out = set(states)
        for s in states:
            while s < n and pat[s] == "**":
                s += 1
                out.add(s)
        return out

    states = closure({0})
    for chunk in key:
        nxt: set[int] = set()
        for s in states:
            if s < n:
                p = pat[s]
                if p == "**":
                    nxt.add(s)
                elif p == "*" or p == chunk:
                    nxt.add(s + 1)
        if not nxt:
            return False
        states = closure(nxt)
    return n in states
