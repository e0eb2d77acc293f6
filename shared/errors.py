"""The one exception hierarchy of wbmpc."""


class WbmpcError(Exception):
    """Base class of every error raised on purpose by wbmpc."""


class MessageError(WbmpcError):
    """A message could not be decoded or failed validation (bad bytes, schema, shape, value)."""


class ConfigError(WbmpcError):
    """A configuration or scenario file is malformed; the message names file, line and key."""


class CommandError(WbmpcError):
    """A velocity command or push was rejected before anything was sent."""


class LockstepTimeout(WbmpcError):
    """In lockstep mode an expected message did not arrive in time."""


class ModelError(WbmpcError):
    """The robot model has a structure the planner's model does not support (joint type, frame)."""


class FormulationError(WbmpcError):
    """The NMPC's QP lacks the structure a QP backend needs (explicit dynamics, stagewise rows)."""
