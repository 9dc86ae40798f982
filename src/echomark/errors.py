"""Exceptions raised at echomark's boundaries.

Every error says what is wrong *and* how to fix it, so that a user never has to read a
traceback from deep inside numpy to find out that a file was truncated.
"""

from __future__ import annotations


class EchomarkError(Exception):
    """Base class of all echomark errors."""


class InputError(EchomarkError, ValueError):
    """Bad input handed to echomark: a file, an array or a parameter.

    Parameters
    ----------
    problem : str
        What is wrong.
    fix : str, optional
        How to fix it.
    source : str, optional
        The file or argument the problem was found in.
    """

    def __init__(self, problem: str, fix: str | None = None, source: str | None = None):
        self.problem = problem
        self.fix = fix
        self.source = source
        msg = f"{source}: {problem}" if source else problem
        if fix:
            msg += f" ({fix})"
        super().__init__(msg)
