"""Exception hierarchy shared by the runtime and synthesis.

Every error raised on bad input names the offending key, the value received and what
is allowed, so a command line tool can print it and exit with code 2.
"""

from __future__ import annotations


class WorkbenchError(Exception):
    """Base class of every error the workbench raises on purpose."""


class ConfigError(WorkbenchError, ValueError):
    """A parameter, scenario, study or artifact file is malformed.

    Attributes:
        key: dotted path of the offending entry, e.g. ``"valve.b"``.
        message: what is wrong with it (the text after ``key: ``).
    """

    def __init__(self, key: str, message: str):
        self.key, self.message = key, message
        super().__init__(f"{key}: {message}")


class ArtifactError(ConfigError):
    """A controller artifact failed validation; it must never be armed."""


class SafetyError(WorkbenchError, RuntimeError):
    """The runtime refused to start or continue because doing so would be unsafe."""
