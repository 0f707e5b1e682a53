"""Exceptions a user can cause. The CLI prints them as one line and exits non-zero."""


class MdgdError(Exception):
    """Base class: the message names the file or pair at fault and what to do."""


class ScanReadError(MdgdError):
    """A scan file is missing, unreadable, empty or holds no finite points."""


class FormatError(MdgdError):
    """A pose, log or graph file does not follow its format."""


class GraphError(MdgdError):
    """A pose graph cannot be used as asked (e.g. no edges, disconnected where it must not be)."""
