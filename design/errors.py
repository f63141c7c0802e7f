"""Exceptions of the design layer. They subclass the builtins so callers can catch
``ValueError``; messages say what was expected, what was found and what to try."""


class DesignError(ValueError):
    """A design cannot be carried out with the given data."""


class LtrConditionError(DesignError):
    """The conditions of the LTR theorem (seed Theorem 1) do not hold."""


class SolverError(DesignError):
    """A numerical solver did not reach a usable solution; ``status`` says how it ended."""

    def __init__(self, message: str, status: str = "unknown"):
        super().__init__(message)
        self.status = status


class InfeasibleError(DesignError):
    """An optimisation problem is infeasible; ``constraints`` names the ones involved."""

    def __init__(self, message: str, constraints: tuple[str, ...] = ()):
        super().__init__(message)
        self.constraints = constraints


class FirmwareError(DesignError):
    """A filters.json block that cannot be realised as second-order sections (or
    coefficients that cannot be quantised); see :mod:`design.fixed_point`."""
