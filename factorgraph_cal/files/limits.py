"""The service's limits (docs/sessions.md); each refusal is a clear 4xx."""

MAX_BODY = 4 * 1024 * 1024
"""Bytes of a request body (413 beyond)."""
MAX_SESSIONS = 1_000
"""Sessions per database (409 beyond)."""
MAX_CONFIGURATIONS = 100_000
"""Configurations per session (409 beyond)."""
MAX_CABLES = 64
"""Cables of a session's robot (400 beyond)."""
MAX_CONFIG_ID = 128
"""Characters of a configuration id (400 beyond; CONFIG_ID says which characters)."""
MAX_NEXT = 50
"""Poses one GET /sessions/{id}/next may ask for (400 beyond)."""
CONFIG_ID_FORBIDDEN = (
    r"\u0000-\u001f\u007f-\u009f\u00ad\u0600-\u0605\u061c\u06dd\u070f\u0890-\u0891\u08e2\u180e\u200b-\u200f"
    r"\u2028-\u202e\u2060-\u2064\u2066-\u206f\ufeff\ufff9-\ufffb"
)
"""Characters no configuration id may hold: the controls, format characters and line and paragraph
separators of the Basic Multilingual Plane (Unicode categories Cc, Cf, Zl, Zp; tests/test_contract.py
holds it equal to unicodedata's). A lone surrogate is not Unicode text at all and is refused as such."""
CONFIG_ID = rf"^[^{CONFIG_ID_FORBIDDEN}]*[^{CONFIG_ID_FORBIDDEN}\s][^{CONFIG_ID_FORBIDDEN}]*$"
"""A configuration id as sent (one regular expression for the OpenAPI schema, the service and
stream): at most MAX_CONFIG_ID characters, none of CONFIG_ID_FORBIDDEN, not only spaces. The id is
the text without its surrounding spaces, as a CSV cell's."""
