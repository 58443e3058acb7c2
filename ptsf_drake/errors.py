"""The project's exceptions, rooted in one class."""


class PtsfError(Exception):
    """Base class of every error ptsf_drake raises on purpose."""


class ConfigurationError(PtsfError, ValueError):
    """A parameter, scenario or initial state is outside what is allowed."""


class UnsafeInitialStateError(ConfigurationError):
    """Some barrier is not positive at the initial state (h_i(0) <= 0)."""


class NonFiniteSignalError(PtsfError, ValueError):
    """A system's input port holds NaN or infinite values."""


class StaleSignalError(PtsfError, ValueError):
    """An input is older than the time-out its consumer was given (e.g. a
    point cloud whose capture time lags the filter's clock)."""
