"""User-facing errors.

Every problem caused by the input (a file, a name, an option, a ray array) is raised as an
``RteclError`` subclass whose message is one line naming the file or field and what was expected.
The CLI prints it as ``rtecl: error: <message>`` and exits with status 2, without a traceback.
"""


class RteclError(Exception):
    """Base class of the errors that the CLI reports as one line with exit status 2."""

    exit_code = 2


class InputError(RteclError):
    """Bad input: a file that is missing or malformed, a bad name, bad rays, bad options."""


class DeviceError(RteclError):
    """An unknown OpenCL device, or a workload that does not fit the chosen device."""
