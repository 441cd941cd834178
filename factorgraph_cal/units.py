"""Units, axis names and exit codes: the constants every module shares (no imports: free to load).

SI inside (m, rad, N, kg); millimetres only on the way out to people: ``2 * MM`` is 2 mm in
metres, ``x / MM`` is a length x (m) in millimetres.
"""

MM = 1e-3
"""One millimetre, in metres: the one unit factor for millimetres (values written ``20 * MM``, lengths
printed ``x / MM``)."""
AXES = "xyz"
"""Component names of a point, in order (parameter names a3.z, b1.x)."""

EXIT_DONE = 0
"""The command did what was asked."""
EXIT_REPORT_FAILED = 1
"""calibrate: the results are written but drawing the report failed (the message says why, and that
`factorgraph-cal report DIR` draws it again)."""
EXIT_BAD_INPUT = 2
"""Bad input (file, row, column and problem on one line) or a request that cannot be served."""
EXIT_NOT_IDENTIFIABLE = 3
"""The data cannot determine some parameters (named in the message)."""
EXIT_NOT_CONVERGED = 4
"""The final optimisation did not converge (results written, converged = false)."""
EXIT_NOT_CERTIFIED = 5
"""certify: at least one check failed."""
EXIT_BROKEN_PIPE = 141
"""Standard output closed before the command finished (piped into ``head``): it stops quietly, with
the code of a process ended by SIGPIPE (128 + 13), as command-line tools do."""
