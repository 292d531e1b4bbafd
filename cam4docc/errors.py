"""User-facing errors, in the lowest layer so that every module can raise them.

``cam4docc`` prints these (and the package's format / config errors, which derive from
``ValueError``) as one line naming the file or record; ``--debug`` shows the traceback with its
cause.
"""


class UserError(Exception):
    """A problem with the user's input (a missing file, a bad option); printed without a traceback."""


def damaged_file_errors() -> tuple[type[BaseException], ...]:
    """What numpy and zipfile raise on a truncated, empty or bit-flipped ``.npz`` (a flipped byte
    can land in an array's text header, which numpy parses as Python): catch these to name the file."""
    import tokenize
    import zipfile
    import zlib

    return (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error, SyntaxError, tokenize.TokenError)


class GeometryError(ValueError):
    """A pose, rotation or box is not valid (not a rotation, non-finite, ...)."""


class Interrupted(BaseException):
    """A run stopped by a signal (SIGTERM, SIGINT, SIGUSR1) after saving what it could; ``cam4docc``
    prints ``message`` as one line and exits ``128 + signum`` (143, 130, 138: what a shell reports
    for a process the signal killed, so a job script can tell pre-emption from failure). A
    BaseException, like KeyboardInterrupt: no ``except Exception`` on its way out swallows it."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum, self.message = int(signum), message

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


#: errno values of a write that the user fixes (disk full, quota, read-only, permissions) -> what to do
_WRITE_ERRORS = {
    "ENOSPC": "free space on that file system or choose another --out",
    "EDQUOT": "the disk quota is used up: free space or choose another --out",
    "EROFS": "the file system is read-only: choose a writable --out",
    "EACCES": "fix its permissions or choose another --out",
    "EPERM": "fix its permissions or choose another --out",
}


def write_error_message(error: OSError, out: str | None = None) -> str | None:
    """One line for an OSError that a full disk, a quota, a read-only file system or missing
    permissions cause, naming the path (``error.filename``; a failed ``write()`` names none:
    then ``out``, the command's output folder) and what to do; None for other OSErrors."""
    import errno

    name = errno.errorcode.get(error.errno or -1, "")
    if name not in _WRITE_ERRORS:
        return None
    where = error.filename or (f"a file under {out}" if out else "a file")
    return f"{where}: {error.strerror or error} ({name}); {_WRITE_ERRORS[name]}"


def unwrap_worker_error(message: str) -> str:
    """A DataLoader worker's error as its own message: torch re-raises it in the main process
    with the worker's whole traceback in its text ("Caught DataError in DataLoader worker
    process 0. Original Traceback (most recent call last): ... DataError: FILE: what is wrong"),
    which would print as 30-40 lines. Other messages come back unchanged."""
    lines = message.rstrip("\n").splitlines()
    if not (lines and lines[0].startswith("Caught ") and "DataLoader worker" in lines[0]):
        return message
    # the traceback's frames are indented; the exception's own line(s) follow the last frame
    last_frame = max((i for i, line in enumerate(lines) if line.startswith(" ")), default=0)
    own = " ".join(lines[last_frame + 1:]).strip()
    type_name, sep, text = own.partition(": ")
    return text if sep and type_name.replace(".", "").replace("_", "").isalnum() else own


def one_line_message(error: BaseException, out: str | None = None) -> str:
    """What ``cam4docc`` prints for a user's error: a worker's error unwrapped, a write error
    with its path and what to do, and the whole as one line."""
    message = write_error_message(error, out) if isinstance(error, OSError) else None
    if message is None:
        message = unwrap_worker_error(str(error))
    return " ".join(message.split())
