"""Time constants: the one place they are defined. Every stamp and duration of the project is an integer count of
nanoseconds (capture stamps are wall-clock ns, freshness uses monotonic ns); these convert.

Standard library only (it imports nothing at all), so every package can import it: ``from units import NS``.
"""

NS = 1_000_000_000  # nanoseconds per second
NS_PER_MS = 1_000_000  # nanoseconds per millisecond
