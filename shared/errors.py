"""Exception types shared by the library, the services and the command line."""


class ConfigError(ValueError):
    """A bad configuration value or command-line argument. The message says what to fix."""


class DesignError(ValueError):
    """A controller design or stability certificate that the mathematics does not validate."""


class MessageError(ValueError):
    """A message that failed to decode or validate (wrong type, shape, schema or non-finite)."""


class SimulationDiverged(RuntimeError):
    """MuJoCo found the physics unstable (NaN, Inf or huge positions, velocities or accelerations)
    and reset it: the run cannot go on. The message says when and where."""


class RecordError(ValueError):
    """A record file (:mod:`shared.records`) that is missing, of another kind or version, or lacks or
    mangles a field. The message names the file and the field."""
