"""The project's exceptions: one base class for every expected input error.

Every error a user can cause by what they ask for (a bad value, a malformed file, a robot
the model cannot describe, weights with no Riccati solution...) is a :class:`ScaraError`
subclass with a message that names the value and the rule. The CLI prints those (and OS
errors) as one line and exits with code 2; anything else is a bug and keeps its traceback.

``ScaraError`` derives from ``ValueError`` so that callers who catch ``ValueError`` keep
working. This module imports nothing: every other module may import it.
"""


class ScaraError(ValueError):
    """An expected input error: the CLI prints the message and exits with code 2."""


class ConfigError(ScaraError):
    """A configuration value outside its rule (a negative period, a gain of the wrong size...)."""


class ModelStructureError(ScaraError):
    """The URDF does not describe the SCARA structure that the paper's model assumes."""


class TrajectoryError(ScaraError):
    """A reference trajectory that cannot be used (malformed, outside the joint limits...)."""


class FaultError(ScaraError):
    """A fault description that cannot be used."""


class RiccatiError(ScaraError):
    """No valid stabilizing solution of eq. (82) for these weights."""


class ThetaTooLargeError(ScaraError):
    """theta makes P^-(k)^-1 - theta W + C^T R^-1 C indefinite (section 5.2)."""


class UnreachableError(ScaraError):
    """A tool pose the arm cannot reach (out of the annulus, or only outside the joint limits)."""


class ScenarioError(ScaraError):
    """A scenario file or field that cannot be used."""


class CacheError(ScaraError):
    """A results cache that cannot be used (e.g. another run holds its lock)."""


class SweepError(ScaraError):
    """Runs of a sweep failed on their input (each failure a ScaraError); the others are cached."""


class SchedulerError(ScaraError):
    """A ``--scheduler`` address that is malformed, unreachable or not a Dask scheduler."""
