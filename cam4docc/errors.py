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
