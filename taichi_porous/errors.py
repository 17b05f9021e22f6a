"""Errors that the CLI turns into one line and an exit code (2: bad input, 3: infeasible)."""
from __future__ import annotations


class _Missing:
    """Value of a key that is absent (shown as ``is missing`` rather than a value)."""

    def __repr__(self) -> str:
        return "<missing>"

    def __reduce__(self):  # pickles as the module singleton
        return "MISSING"


MISSING = _Missing()


def _plain(value):
    """Tuples shown as lists: what the user wrote in TOML."""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


class InputError(Exception):
    """Bad input: names the file, the key, the value and what was expected. CLI exit 2.

    ``key`` is dotted with list indices (``agents[1].v_max``), or ``<file>`` / ``<syntax>`` for a
    file that cannot be read or parsed. The message is always one line.
    """

    exit_code = 2

    def __init__(self, file, key: str, value, expected: str) -> None:
        self.file, self.key, self.value, self.expected = str(file), key, value, expected
        if value is MISSING:
            text = f"{self.file}: {key} is missing: expected {expected}"
        else:
            shown = repr(_plain(value))
            if len(shown) > 80:
                shown = shown[:77] + "..."
            text = f"{self.file}: {key} = {shown}: expected {expected}"
        super().__init__(" ".join(text.splitlines()))  # a path or message with a newline stays one line

    def __reduce__(self):  # picklable across processes (the default would call __init__(message))
        return type(self), (self.file, self.key, self.value, self.expected)


class InfeasibleError(Exception):
    """The problem has no plan; the message says why. CLI exit 3."""

    exit_code = 3


class SolverError(RuntimeError):
    """A linear solve diverged or produced NaN; carries the residual history."""

    def __init__(self, message: str, residual_history) -> None:
        super().__init__(message)
        self.residual_history = list(residual_history)

    def __reduce__(self):
        return type(self), (self.args[0], self.residual_history)
