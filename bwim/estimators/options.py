"""Solver options as the estimators handle them: merged over tuned defaults, frozen into cache keys.

CasADi takes options as (nested) dicts; the estimators keep a tuned default set per solver, merge
the user's ``solver_options`` over it and key their solver caches on the result, so two calls
with the same options share one built solver.
"""
from __future__ import annotations


def nested(options: dict | None) -> dict:
    """``options`` with CasADi's dotted keys as nested dicts: ``{"ipopt.max_iter": 5}`` is
    ``{"ipopt": {"max_iter": 5}}``.  CasADi takes both spellings and lets the dotted one win, so a
    user's ``{ipopt = {max_iter = 5}}`` merged beside a default ``"ipopt.max_iter"`` would be
    silently ignored; written one way, the user's value replaces the default."""
    out: dict = {}
    for key, value in (options or {}).items():
        if isinstance(value, dict):
            value = nested(value)
        if isinstance(key, str) and "." in key:
            head, rest = key.split(".", 1)
            value = nested({rest: value})
            key = head
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_options(out[key], value)
        else:
            out[key] = value
    return out


def merge_options(base: dict, extra: dict | None) -> dict:
    """``base`` updated by ``extra``; nested dicts (a plugin's own options) are merged, not
    replaced, and dotted keys count as nested (:func:`nested`)."""
    out = nested(base)
    for key, value in nested(extra).items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_options(out[key], value)
        else:
            out[key] = value
    return out


def freeze_options(value):
    """A hashable copy of an options value (dicts and lists nested), for a cache key."""
    if isinstance(value, dict):
        return tuple(sorted((k, freeze_options(v)) for k, v in value.items()))
    if isinstance(value, (list, tuple)):
        return tuple(freeze_options(v) for v in value)
    return value
