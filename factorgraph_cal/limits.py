"""The service's limits (README, "Incremental calibration and the service"); each refusal is a clear 4xx."""

MAX_BODY = 4 * 1024 * 1024
"""Bytes of a request body (413 beyond)."""
MAX_SESSIONS = 1_000
"""Sessions per database (409 beyond)."""
MAX_CONFIGURATIONS = 100_000
"""Configurations per session (409 beyond)."""
MAX_CABLES = 64
"""Cables of a session's robot (400 beyond)."""
MAX_CONFIG_ID = 128
"""Characters of a configuration id, all printable (400 otherwise)."""
MAX_NEXT = 50
"""Poses one GET /sessions/{id}/next may ask for (400 beyond)."""
