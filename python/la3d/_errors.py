"""The exceptions la3d raises beside Python's own (ValueError, TypeError, OSError for bad
arguments and files)."""


class Error(Exception):
    """Every la3d error that is not a bad argument."""


class Unreachable(Error, ConnectionError):
    """The coordinator did not answer (refused, timed out, TLS failed)."""


class ApiError(Error):
    """The coordinator answered an error: `status` (HTTP), `code` (stable, such as
    ``not_found``, ``bad_dataset``, ``path_outside_roots``, ``conflict``), `message`, and
    `transient` (worth trying again later)."""

    def __init__(self, text: str, status: int, code: str, message: str, transient: bool):
        super().__init__(text)
        self.status = status
        self.code = code
        self.message = message
        self.transient = transient
