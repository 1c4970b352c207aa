"""One error tree. The CLI turns any :class:`BenchError` into one line on stderr and exit 1."""


class BenchError(Exception):
    """Base of every error the suite raises on purpose (bad input, bad configuration)."""


class LogError(BenchError):
    """A flight log is missing, malformed or inconsistent. The message names the file."""


class PluginError(BenchError):
    """A method plug-in cannot be found, imported or does not follow the interface."""


class ParameterError(BenchError):
    """A parameter override names an unknown key or has the wrong type."""


class DatasetError(BenchError):
    """A suite or dataset name is unknown or cannot be built."""
