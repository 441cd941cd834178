"""Units, axis names, exit codes and the calibration's choices: the constants every module shares (no
imports: free to load; the command line's parser takes its choices from here without importing GTSAM).

SI inside (m, rad, N, kg); millimetres only on the way out to people: ``2 * MM`` is 2 mm in
metres, ``x / MM`` is a length x (m) in millimetres.
"""

MM = 1e-3
"""One millimetre, in metres: the one unit factor for millimetres (values written ``20 * MM``, lengths
printed ``x / MM``)."""
AXES = "xyz"
"""Component names of a point, in order (parameter names a3.z, b1.x)."""

METHODS = ("wls", "odr", "chi2")
"""Calibration methods (§3.1): poses held at the tracker, estimated
with tracker priors, and with priors on the parameters."""
KERNELS = ("welsch", "huber", "cauchy", "tukey", "gemanmcclure", "none")
"""M-estimators of the robust screening ('none': no screening)."""
SCHEMES = ("complete", "alternating")
"""Solve schemes: one solve over poses and parameters (Algorithm 2),
or FK and identification alternating (Algorithm 1)."""
TRACKER_FRAMES = ("tracker", "estimate")
"""--tracker-frame: results in the tracker's frame, or the tracker's pose in the base frame estimated."""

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


MODELS = ("inextensible", "elastic", "catenary")
"""The calibration models check-cables compares ('catenary' only where a linear mass is known)."""
