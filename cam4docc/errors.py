"""User-facing errors, in the lowest layer so that every module can raise them.

``cam4docc`` prints these (and the package's format / config errors, which derive from
``ValueError``) as one line naming the file or record; ``--debug`` shows the traceback with its
cause.
"""


class UserError(Exception):
    """A problem with the user's input (a missing file, a bad option); printed without a traceback."""
