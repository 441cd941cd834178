"""The factorgraph-cal command: parse, call the library, print. Bad input: one line, exit code 2."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """A bad option value, reported like bad input."""


def _cmd_fk(args) -> int:
    from .io import load_measurements, load_robot, save_poses
    from .kinematics import forward_kinematics

    robot = load_robot(args.robot)
    meas = load_measurements(args.measurements, robot.m)
    fk = forward_kinematics(robot, meas.rho, jacobian=args.jacobian)
    out = args.out or Path(args.measurements).with_name("poses.csv")
    save_poses(out, meas.ids, fk.positions, fk.rotations, fk.residual_rms)
    r = fk.residual_rms * 1e3
    print(f"FK_LS ({args.jacobian} Jacobian) on {len(meas)} configurations of {robot.name} ({robot.m} cables)")
    print(f"  converged        {int(fk.converged.sum())}/{len(meas)}")
    print(f"  iterations       median {np.median(fk.iterations):.0f}, max {fk.iterations.max()}")
    print(f"  residual RMS     median {np.median(r):.3f} mm, max {r.max():.3f} mm  (quality index, §2.1.3)")
    print(f"  wrote {out}")
    return 0 if fk.converged.all() else 4


def _cmd_simulate(args) -> int:
    from .io import load_robot
    from .simulate import simulate

    robot = load_robot(args.robot)
    try:
        data = simulate(
            robot, configs=args.configs, validation=args.validation, outliers=args.outliers, seed=args.seed,
            workspace=tuple(args.workspace), rotation_deg=args.rotation_deg, tracker=not args.no_tracker, sampling=args.sampling,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    data.write(args.out)
    print(f"simulated {args.configs} configurations of {robot.name} ({args.validation} validation, "
          f"{len(data.outliers)} outliers, seed {args.seed}) in {args.out}/: robot.toml measurements.csv truth.toml")
    return 0


EXIT_NOT_IDENTIFIABLE = 3
EXIT_NOT_CONVERGED = 4


def _cmd_calibrate(args) -> int:
    from .identifiability import NotIdentifiable
    from .io import load_measurements, load_robot
    from .results import summary, write_results
    from .solve import ProblemError, calibrate

    robot = load_robot(args.robot)
    meas = load_measurements(args.measurements, robot.m)
    estimate = tuple(e.strip() for e in args.estimate.split(",") if e.strip())
    try:
        result = calibrate(robot, meas, method=args.method, self_calibration=args.self, robust=args.robust,
                           estimate=estimate, scheme=args.scheme, max_iterations=args.max_iterations)
    except ProblemError as exc:
        raise UsageError(str(exc)) from None
    except NotIdentifiable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_NOT_IDENTIFIABLE
    write_results(result, args.out, meas)
    print(summary(result))
    print(f"\nwrote {args.out}/results.json, robot.toml, poses.csv")
    if not args.no_report:
        from .report import write_report

        html, _ = write_report(args.out)
        print(f"wrote the report: {html}")
    if not result.converged:
        print("error: the final optimisation did not converge (results written, flagged converged = false)", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0


def _cmd_report(args) -> int:
    from .report import write_report

    if not (Path(args.results) / "results.json").exists():
        raise UsageError(f"{args.results}: no results.json (run `factorgraph-cal calibrate ... --out {args.results}` first)")
    html, md = write_report(args.results)
    print(f"wrote {html} and {md}")
    return 0


def _cmd_reproduce(args) -> int:
    from .io import load_measurements, load_robot, load_truth
    from .paper import reproduce

    data = Path(args.data)
    robot = load_robot(data / "robot.toml")
    truth = load_truth(data / "truth.toml")[0] if args.seeds else None
    text = reproduce(robot, load_measurements(data / "measurements.csv", robot.m), args.out, truth, range(1, args.seeds + 1))
    print(text)
    print(f"wrote {args.out}/tables.md, figure4.png, figure5.png{', orienting.md' if args.seeds else ''} and a report per method")
    return 0


def _cmd_check_cables(args) -> int:
    import json

    from .cables import CableProperties, check_cables, figure_cables
    from .io import atomic_write, load_measurements, load_robot
    from .kinematics import forward_kinematics

    robot = load_robot(args.robot)
    meas = load_measurements(args.measurements, robot.m)
    for name in ("diameter", "youngs_modulus", "linear_mass"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    cable = CableProperties(args.diameter, args.youngs_modulus, args.linear_mass)
    if meas.has_tracker.all():
        P, R, where = meas.tracker_positions, meas.tracker_rotations, "tracker poses"
    else:
        fk = forward_kinematics(robot, meas.rho)
        P, R, where = fk.positions, fk.rotations, "FK_LS poses"
    try:
        check = check_cables(robot, meas, P, R, cable)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print(f"cable model check of {robot.name}: {len(meas)} configurations at their {where}, tensions {check.tension_source}")
    print(f"  cable: d = {cable.diameter * 1e3:g} mm, E = {cable.youngs_modulus / 1e9:g} GPa, EA = {cable.axial_stiffness / 1e3:.1f} kN, "
          f"{cable.linear_mass * 1e3:g} g/m")
    print(f"  {'cable':6s}{'tension (N)':>16s}{'stretch max (mm)':>18s}{'sag max (mm)':>15s}")
    for i in range(robot.m):
        print(f"  {i + 1:<6d}{check.tensions[:, i].min():7.1f}–{check.tensions[:, i].max():<7.1f}"
              f"{check.stretch[:, i].max() * 1e3:14.3f}{check.sag[:, i].max() * 1e3:15.4f}")
    print(f"  verdict: {check.verdict()}")
    if args.out:
        from .report import png_bytes

        out = Path(args.out)
        atomic_write(out / "cables.png", png_bytes(figure_cables(check)))
        atomic_write(out / "cables.json", json.dumps({
            "holds": check.holds, "verdict": check.verdict(), "tension_source": check.tension_source,
            "sigma_cable_length": check.sigma, "stretch_max": float(check.stretch.max()), "sag_max": float(check.sag.max()),
            "cable": {"diameter": cable.diameter, "youngs_modulus": cable.youngs_modulus, "linear_mass": cable.linear_mass},
            "configurations": check.ids, "stretch": check.stretch.tolist(), "sag": check.sag.tolist(), "tensions": check.tensions.tolist(),
        }, indent=1))
        print(f"  wrote {out / 'cables.json'} and {out / 'cables.png'} (the report of a results folder shows it)")
    return 0


def _cmd_certify(args) -> int:
    from .certify import EXIT_NOT_CERTIFIED, certify, write_certificate

    if not (Path(args.results) / "results.json").exists():
        raise UsageError(f"{args.results}: no results.json (run `factorgraph-cal calibrate ... --out {args.results}` first)")
    if args.trials < 10 or args.jobs < 1:
        raise UsageError("--trials must be at least 10 and --jobs at least 1")
    if args.notebook:
        from .notebook import run_certification_notebook

        path = run_certification_notebook(args.results, trials=args.trials, jobs=args.jobs)
        print(f"wrote the executed notebook {path}")
    cert = certify(args.results, trials=args.trials, jobs=args.jobs, progress=not args.quiet)
    print(cert.table())
    print(f"wrote {write_certificate(cert, args.results)}")
    return 0 if cert.certified else EXIT_NOT_CERTIFIED


TOKEN_ENV = "FACTORGRAPH_CAL_TOKEN"
MIN_TOKEN = 16  # characters


def _cmd_serve(args) -> int:
    import os

    from .service import is_loopback, serve
    from .store import default_path

    token = os.environ.get(TOKEN_ENV) or None
    if args.token_file:
        try:
            token = Path(args.token_file).read_text().strip()
        except OSError as exc:
            raise UsageError(f"{args.token_file}: cannot read the token file: {exc.strerror}") from None
    if token is not None and len(token) < MIN_TOKEN:
        raise UsageError(f"the token has {len(token)} characters: use at least {MIN_TOKEN} (e.g. `openssl rand -hex 32`)")
    if token is None and not is_loopback(args.host):
        raise UsageError(f"serving on {args.host} (not loopback) needs a token: set {TOKEN_ENV} or pass --token-file PATH; "
                         "clients then send 'Authorization: Bearer <token>'")
    db = Path(args.db) if args.db else default_path()
    print(f"factorgraph-cal service on http://{args.host}:{args.port} (store {db}{', token required' if token else ''})", flush=True)
    serve(args.host, args.port, str(db), token, args.allowed_host)
    return 0


def _cmd_stream(args) -> int:
    import json

    from .incremental import IncrementalCalibration
    from .io import InputError, load_robot
    from .rows import LineReader
    from .solve import ProblemError

    robot = load_robot(args.robot)
    estimate = tuple(e.strip() for e in args.estimate.split(",") if e.strip())
    try:
        session = IncrementalCalibration(robot, method=args.method, self_calibration=args.self, robust=args.robust, estimate=estimate)
    except ProblemError as exc:
        raise UsageError(str(exc)) from None
    reader, errors = LineReader(robot, "stdin"), 0
    for n, line in enumerate(sys.stdin, 1):
        try:
            meas = reader.parse(n, line)
            if meas is None:
                continue
            session.add(meas)
        except (InputError, ProblemError) as exc:
            errors += 1
            print(f"error: {exc}", file=sys.stderr)
            print(json.dumps({"error": str(exc)}), flush=True)
            continue
        print(json.dumps(session.to_json()), flush=True)
    session.refine()
    print(json.dumps({**session.to_json(covariance=True), "final": True}), flush=True)
    return EXIT_BAD_INPUT if errors else 0


def build_parser() -> argparse.ArgumentParser:
    from .kinematics import JACOBIANS

    parser = argparse.ArgumentParser(prog="factorgraph-cal", description="Calibration of cable-driven parallel robots.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("fk", help="forward kinematics (FK_LS) of every configuration")
    p.add_argument("robot")
    p.add_argument("measurements")
    p.add_argument("--out", help="poses CSV to write (default: poses.csv beside the measurements)")
    p.add_argument("--jacobian", choices=JACOBIANS, default="exact")
    p.set_defaults(func=_cmd_fk)

    p = sub.add_parser("simulate", help="a dataset with ground truth, measured on ROBOT (taken as the truth)")
    p.add_argument("robot")
    p.add_argument("--out", required=True)
    p.add_argument("--configs", type=int, default=44)
    p.add_argument("--validation", type=int, default=10)
    p.add_argument("--outliers", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workspace", type=float, nargs=3, default=[0.3, 0.3, 0.3], metavar=("DX", "DY", "DZ"))
    p.add_argument("--rotation-deg", type=float, default=5.0)
    p.add_argument("--no-tracker", action="store_true")
    p.add_argument("--sampling", choices=("uniform", "border"), default="uniform",
                   help="poses anywhere in the workspace, or near its borders as in §4.3.1")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("calibrate", help="identify anchors and offsets (and attachments) with their covariance")
    p.add_argument("robot")
    p.add_argument("measurements")
    p.add_argument("--method", choices=("wls", "odr", "chi2"), default="odr")
    p.add_argument("--self", action="store_true", help="self-calibration from cable lengths alone (§3.2.2)")
    p.add_argument("--robust", default="welsch", help="welsch (the paper's scaled Gaussian), huber, cauchy, tukey, gemanmcclure or none")
    p.add_argument("--estimate", default="anchors,offsets", help="anchors,offsets or anchors,offsets,attachments")
    p.add_argument("--scheme", choices=("complete", "alternating"), default="complete")
    p.add_argument("--max-iterations", type=int, default=200)
    p.add_argument("--no-report", action="store_true", help="skip report.html and report.md")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("reproduce-paper", help="Tables 1 and 2 and Figures 4 and 5 of the paper on the bundled data")
    p.add_argument("--out", default="reports/paper")
    p.add_argument("--seeds", type=int, default=20, help="also repeat the experiment on this many simulated datasets (orienting.md); 0: skip")
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[1] / "data" / "reelax8"), help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_reproduce)

    from .cables import DEFAULT_DIAMETER, DEFAULT_LINEAR_MASS, DEFAULT_YOUNGS_MODULUS

    p = sub.add_parser("check-cables", help="is the massless, inextensible cable model good enough (stretch, sag)?")
    p.add_argument("robot")
    p.add_argument("measurements")
    p.add_argument("--diameter", type=float, default=DEFAULT_DIAMETER, help="m (default: the paper's 1.2 mm 1×19 steel strand)")
    p.add_argument("--youngs-modulus", type=float, default=DEFAULT_YOUNGS_MODULUS, help="Pa, on the nominal section")
    p.add_argument("--linear-mass", type=float, default=DEFAULT_LINEAR_MASS, help="kg/m")
    p.add_argument("--out", help="folder for cables.json and cables.png (a results folder: its report shows them)")
    p.set_defaults(func=_cmd_check_cables)

    p = sub.add_parser("certify", help="certify a calibration: checks and Monte Carlo covariance consistency")
    p.add_argument("results")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--notebook", action="store_true", help="also write the executed certification notebook beside the results")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_certify)

    p = sub.add_parser("serve", help="the HTTP JSON service (incremental sessions, SQLite store)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (loopback by default; any other needs a token)")
    p.add_argument("--port", type=int, default=8750)
    p.add_argument("--db", help="SQLite store (default: service.sqlite in the per-user data directory)")
    p.add_argument("--token-file", help=f"file holding the bearer token every request must send (or set {TOKEN_ENV})")
    p.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                   help="a further name clients may use in the Host header (repeatable)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("stream", help="incremental calibration of measurement rows read on stdin (CSV or JSON lines)")
    p.add_argument("robot")
    p.add_argument("--method", choices=("wls", "odr", "chi2"), default="odr")
    p.add_argument("--self", action="store_true")
    p.add_argument("--robust", default="welsch")
    p.add_argument("--estimate", default="anchors,offsets")
    p.set_defaults(func=_cmd_stream)

    p = sub.add_parser("report", help="report.html and report.md of a results folder")
    p.add_argument("results")
    p.set_defaults(func=_cmd_report)
    return parser


def main(argv=None) -> int:
    from .io import InputError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (InputError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
