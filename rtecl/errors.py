"""User-facing errors.

Every problem caused by the input (a file, a name, an option, a ray array) is raised as an
``RteclError`` subclass whose message is one line naming the file or field and what was expected.
The CLI prints it as ``rtecl: error: <message>`` and exits with status 2, without a traceback.
A broken invariant of rtecl's own is an ``InternalError``: a bug, not bad input (exit status 3).
"""


class RteclError(Exception):
    """Base class of the errors that the CLI reports as one line with exit status 2."""

    exit_code = 2


class InputError(RteclError):
    """Bad input: a file that is missing or malformed, a bad name, bad rays, bad options."""


class DeviceError(RteclError):
    """An unknown OpenCL device, or a workload that does not fit the chosen device."""


class InternalError(Exception):
    """An internal consistency check failed: a bug in rtecl, whatever the input. The CLI says
    so in one line and exits with status 3 (``RTECL_DEBUG=1`` shows the traceback)."""

    exit_code = 3
