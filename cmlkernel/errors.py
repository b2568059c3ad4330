"""Exception hierarchy of cmlkernel.

Every error a user can cause derives from :class:`CmlError`; the command line turns
them into one line on stderr and exit code 2. Each error says what was wrong and where
(the argument, entity, file and line, or configuration key).
"""

from __future__ import annotations


class CmlError(Exception):
    """Root of every error raised on bad input to cmlkernel."""


class ShapeError(CmlError, ValueError):
    """An array argument has the wrong shape."""


class NonFiniteError(CmlError, ValueError):
    """An array argument holds NaN or infinity."""


class CovarianceError(CmlError, ValueError):
    """A covariance matrix is not symmetric positive definite."""


class UnknownEntityError(CmlError, KeyError):
    """An entity id is not in the state."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else "unknown entity"


class UnknownFeatureTypeError(CmlError, KeyError):
    """A feature type name is not registered."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown feature type"


class ConfigError(CmlError, ValueError):
    """A configuration or scenario value is missing, unknown, mistyped or impossible.

    ``key`` is the dotted path of the offending key (``sensors[0].sigma_range``) and
    ``source`` the file it came from, when known.
    """

    def __init__(self, message: str, key: str | None = None, source: str | None = None):
        self.key = key
        self.source = source
        self.message = message
        where = ": ".join(p for p in (source, key) if p)
        super().__init__(f"{where}: {message}" if where else message)


class DataFormatError(CmlError, ValueError):
    """A log or data file has a malformed line; names the file and line number."""

    def __init__(self, message: str, path: str | None = None, line: int | None = None):
        self.path = path
        self.line = line
        where = str(path) if path is not None else "<input>"
        if line is not None:
            where += f":{line}"
        super().__init__(f"{where}: {message}")


class NoEventsError(CmlError, ValueError):
    """An input produced nothing to run on (an empty log, a file of another format)."""


class ResourceLimitError(CmlError, ValueError):
    """An input asks for more than a stated limit (steps, landmarks, detections, runs); the
    message gives the estimate, the limit and how to go past it."""


class HealthError(CmlError, ArithmeticError):
    """The filter's state went bad during a run (a covariance that is no longer symmetric
    positive definite, a non-finite estimate); names the step."""


class AssociationError(CmlError, ValueError):
    """A data-association input is malformed (for example a NaN measurement)."""
