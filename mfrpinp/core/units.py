"""Units shared by every stream: one definition, imported everywhere (no I/O)."""

NS = 1_000_000_000  # nanoseconds per second: every stamp, on the wire and in logs, is int64 ns
