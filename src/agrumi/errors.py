"""The one exception family of agrumi.

The library raises these and never prints or exits; the CLI turns them into one
line on stderr and exit code 1. Every message names the file (when there is one),
the field and what was expected.
"""


class AgrumiError(Exception):
    """Base of every error agrumi raises on purpose."""


class ConfigError(AgrumiError):
    """A session.yaml or calibration file that does not validate."""


class FormatError(AgrumiError):
    """A data file (video, IMU, trajectory, ...) that cannot be read as its format says."""


class InputError(AgrumiError):
    """Arguments or data that are well formed but make no sense together."""


class OutputError(AgrumiError):
    """An output that cannot be written: the path and what was being done."""
