"""The prcl error hierarchy: every failure a user can cause or meet is a PrclError.

The command line turns these into one line on stderr (exit 1 for data/device problems);
library callers can catch the base class or the precise subclass.
"""


class PrclError(Exception):
    """Base class of every error prcl raises on purpose."""


class InputError(PrclError, ValueError):
    """An argument or input array is not acceptable (shape, dtype, values, parameters)."""


class DeviceError(PrclError, RuntimeError):
    """No usable OpenCL platform/device, or an unknown device id."""


class BuildError(DeviceError):
    """An OpenCL program failed to build; the message carries log, options and saved source."""


class DeviceMemoryError(DeviceError, MemoryError):
    """A run needs more device memory than the device offers."""


class DivergenceError(PrclError, ArithmeticError):
    """The iteration produced non-finite values and no sequence weight is left to back off."""
