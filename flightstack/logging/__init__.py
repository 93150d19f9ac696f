"""Flight logs, as PX4's logger writes them: ``ulog`` (the ULog writer: the format pyulog, PlotJuggler
and Flight Review read) and ``logger`` (the flight logger of ``sitl run`` and ``sitl serve``: PX4's
topics at PX4's rates, recorded by the loop and written by a thread of its own).

Named ``flightstack.logging``; it never shadows Python's ``logging`` because the code base uses
absolute imports only.
"""

from flightstack.logging.ulog import LogLevel, ULogError, ULogWriter

__all__ = ["LogLevel", "ULogError", "ULogWriter"]
