"""User-facing errors.

Anything a user can cause (a bad config key, a corrupt file, mismatched image
sizes, a wrong checkpoint) raises a subclass of `NbsError` with a message that
names the problem. The CLI prints these as one line instead of a traceback.
"""


class NbsError(Exception):
    """Base class for errors caused by user input rather than by a bug."""

    exit_code = 2  # what the CLI exits with


class WriteFailure(NbsError):
    """Writing a checkpoint or a log failed (no space left, quota, read-only
    disk): nothing done so far is lost, and rerunning the same command resumes.
    The CLI exits with 75 (EX_TEMPFAIL: try again once the cause is gone)."""

    exit_code = 75


class ConfigError(NbsError):
    """A config file or override is invalid (unknown key, wrong type, ...)."""


class DataError(NbsError):
    """A dataset file is missing, unreadable or inconsistent."""


class CheckpointError(NbsError):
    """A checkpoint is missing, corrupt, or does not match the config."""


class InputError(NbsError):
    """An input image or argument is unusable (wrong size, unreadable, ...)."""


def first_line(error: BaseException) -> str:
    """An exception in one line: "Type: first line of its message" (XLA's and
    orbax's run to pages), or the type's name for an empty message."""
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__
