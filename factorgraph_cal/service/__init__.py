"""The HTTP service over incremental sessions, and its SQLite store."""
