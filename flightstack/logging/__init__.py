"""Flight logs: a ULog writer (PX4's log format) that pyulog, PlotJuggler and Flight Review read.

Named ``flightstack.logging``; it never shadows Python's ``logging`` because the code base uses
absolute imports only.
"""

from flightstack.logging.ulog import LogLevel, ULogError, ULogWriter

__all__ = ["LogLevel", "ULogError", "ULogWriter"]
