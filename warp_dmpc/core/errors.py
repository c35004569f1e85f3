"""Named exceptions. The CLI turns each into a one-line message and exit code 2."""


class DmpcError(Exception):
    """Base class of every error warp-dmpc raises on purpose."""


class UnknownRobotError(DmpcError):
    """A robot name that is neither a shipped model nor an existing MJCF path."""


class ModelFormatError(DmpcError):
    """An MJCF file that is missing, malformed, or not a serial chain of hinge joints."""


class ShapeError(DmpcError, ValueError):
    """An array given to a launcher with the wrong shape or dtype."""


class NonFiniteError(DmpcError, ValueError):
    """An array given to a launcher that holds NaN or infinity."""


class UnknownLinkError(DmpcError, KeyError):
    """A link name the robot does not have."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""
