"""How a component states the rules of its own arguments, so that one statement serves both its constructor
and the run's config check (:func:`forsim.config.validate`).

A component keeps its rules beside it, as a function ``*_problems(node, key)`` over its arguments or its
config node (a ``DictConfig`` or a plain mapping), built from :class:`Rules`; each problem names the key that
holds the value (``model.d_model=-3 must be a whole number (>= 1)``). Its constructor raises them
(:func:`check`), so a component built directly refuses a bad argument as ``python -m forsim.run`` refuses a bad
config; ``validate`` gathers every group's problems into one :class:`ConfigError` before anything is written.

A key a rule reads must be there: a missing key is a problem naming it, not a skipped check. A key whose
rule says ``nullable`` may hold null (``budget.finetune.torch_worlds: null``); it still has to be present.

Imports only omegaconf: the rules' modules are read by the config check, which answers in a second, without
torch.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from omegaconf import OmegaConf

__all__ = ["MISSING", "ConfigError", "Rules", "check", "invalid_config"]


class ConfigError(ValueError):
    """An impossible value in the composed config (or a component's arguments); the message names the key
    and the fix."""


class _Missing:
    def __repr__(self) -> str:
        return "MISSING"

    def __bool__(self) -> bool:
        return False


MISSING: Any = _Missing()  # what :func:`lookup` gives for a key the node lacks (null is None)


def lookup(node, key: str):
    """``node``'s value at the dotted ``key`` (a ``DictConfig`` or nested mappings), ``MISSING`` where a part
    of the path is absent; an explicit null is None."""
    value = node
    parts = key.split(".")
    for i, part in enumerate(parts):
        if OmegaConf.is_config(value):
            return OmegaConf.select(value, ".".join(parts[i:]), default=MISSING)
        if not isinstance(value, Mapping) or part not in value:
            return MISSING
        value = value[part]
    return value


def invalid_config(problems: Iterable[str]) -> str:
    """The message of a :class:`ConfigError` listing ``problems``."""
    return ("invalid config:\n  - " + "\n  - ".join(problems)
            + "\nFix the value on the command line (key=value) or in its config file.")


def check(problems: Sequence[str]) -> None:
    """Raise a :class:`ConfigError` listing ``problems``, if there are any (a constructor's last word on its
    arguments)."""
    if problems:
        raise ConfigError(invalid_config(problems))


def is_number(value) -> bool:
    """A number, not a bool."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def is_whole(value, minimum: int = 1) -> bool:
    """A whole number ``>= minimum``, not a bool."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


class Rules:
    """The problems of one config node (or a component's arguments as a mapping), each naming its key as
    ``<prefix>.<key>``. A rule returns the value where it holds (None for an allowed null) and records a
    problem, returning ``MISSING``, where it does not."""

    def __init__(self, node, prefix: str = "") -> None:
        self.node, self.prefix = node, prefix
        self.problems: list[str] = []

    def key(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def add(self, problem: str) -> None:
        self.problems.append(problem)

    def get(self, key: str, nullable: bool = False, optional: bool = False):
        """The value at ``key``; a problem when it is missing (unless ``optional``: only for a key that the code
        reading it defaults) or null (unless ``nullable``)."""
        value = lookup(self.node, key)
        if value is MISSING:
            if not optional:
                self.add(f"{self.key(key)} is missing: the config must set it (add it to its YAML file)")
        elif value is None and not nullable:
            self.add(f"{self.key(key)}=None: a value is required here (not null)")
            return MISSING
        return value

    def _rule(self, key: str, nullable: bool, holds, requirement: str, optional: bool = False):
        value = self.get(key, nullable, optional)
        if value is MISSING or value is None:
            return value
        if not holds(value):
            self.add(f"{self.key(key)}={value!r} {requirement}")
            return MISSING
        return value

    def whole(self, key: str, minimum: int = 1, nullable: bool = False, why: str = "", optional: bool = False,
              maximum: int | None = None):
        """A whole number ``>= minimum`` (and ``<= maximum`` where given; not a bool)."""
        bound = f">= {minimum}" if maximum is None else f">= {minimum}, <= {maximum:_}"
        return self._rule(key, nullable, lambda v: is_whole(v, minimum)
                          and (maximum is None or v <= maximum),
                          f"must be a whole number ({bound}){f' ({why})' if why else ''}", optional)

    def positive(self, key: str, nullable: bool = False):
        """A number ``> 0``."""
        return self._rule(key, nullable, lambda v: is_number(v) and v > 0, "must be > 0")

    def number(self, key: str, nullable: bool = False):
        """Any number (not a bool)."""
        return self._rule(key, nullable, is_number, "must be a number")

    def fraction(self, key: str, closed: bool = False, nullable: bool = False):
        """A number in ``(0, 1)``, or ``(0, 1]`` where ``closed``."""
        return self._rule(key, nullable, lambda v: is_number(v) and (0.0 < v <= 1.0 if closed else 0.0 < v < 1.0),
                          f"must be in (0, 1{']' if closed else ')'}")

    def one_of(self, key: str, choices: Sequence, nullable: bool = False):
        """One of ``choices``."""
        value = self.get(key, nullable)
        if value is MISSING or value is None:
            return value
        if value not in choices:
            self.add(f"{self.key(key)}={value!r}: one of {', '.join(map(str, choices))}")
            return MISSING
        return value
