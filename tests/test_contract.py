"""The OpenAPI document is the service's contract: Schemathesis, every check, against a real server
process (bounded examples), with and without a token."""

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from servers import ROBOT_TEXT, ROWS, Server

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
HERE = Path(__file__).resolve().parent
# Every expectation is Schemathesis' default: a body that fits the schema is never refused with 400
# (a robot file is a string of format factorgraph-cal-robot, which contract_hooks teaches it; rows that
# do not fit the session's robot are 409).
CONFIG = """
[parameters]
sid = "{sid}"
"""


@pytest.mark.parametrize("token", [None, "t" * 32], ids=["loopback", "token"])
def test_schemathesis_finds_no_failure(tmp_path, token):
    args = ["--token-file", str(tmp_path / "token")] if token else []
    if token:
        (tmp_path / "token").write_text(token)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    server = Server(tmp_path / "store.sqlite", *args).start(headers=headers)
    try:
        with httpx.Client(base_url=server.url, headers=headers, timeout=60) as c:
            sid = c.post("/sessions", json={"robot": ROBOT_TEXT}).json()["id"]
            assert (
                c.post(f"/sessions/{sid}/configurations", json={"configurations": ROWS[:3]}).status_code
                == 200
            )
            spec = c.get("/openapi.json").json()
        statuses = {s for path in spec["paths"].values() for op in path.values() for s in op["responses"]}
        assert statuses == {"200", "201", "400", "401", "404", "405", "409", "413", "500", "503", "507"}
        (tmp_path / "schemathesis.toml").write_text(CONFIG.format(sid=sid))
        cmd = [
            str(SCHEMATHESIS),
            "--config-file",
            str(tmp_path / "schemathesis.toml"),
            "run",
            f"{server.url}/openapi.json",
            "--checks",
            "all",
            "--max-examples",
            "10",
            "--workers",
            "1",
            "--seed",
            "1",
            "--request-timeout",
            "60",
        ]
        if token:
            cmd += ["-H", f"Authorization: Bearer {token}"]
        env = {
            **os.environ,
            "SCHEMATHESIS_HOOKS": "contract_hooks",
            "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
        }
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
        assert run.returncode == 0, run.stdout[-6000:]
        assert " passed" in run.stdout and "failure" not in run.stdout.split("SUMMARY")[-1].lower()
        assert "Warnings:" not in run.stdout.split("SUMMARY")[-1], run.stdout[-3000:]
    finally:
        server.stop()


def test_the_schemas_rules_are_the_services():
    """The characters no configuration id may hold are Unicode's controls, format characters and
    line/paragraph separators of the BMP (as unicodedata lists them), and the groups a session may
    estimate are the calibration's."""
    import re
    import unicodedata

    from factorgraph_cal.calibration.pipeline import ESTIMATES
    from factorgraph_cal.files.limits import CONFIG_ID_FORBIDDEN
    from factorgraph_cal.service.app import ESTIMATES as SERVED

    forbidden = re.compile(f"[{CONFIG_ID_FORBIDDEN}]")
    listed = {c for c in range(0x10000) if not 0xD800 <= c <= 0xDFFF and forbidden.match(chr(c))}
    expected = {c for c in range(0x10000) if unicodedata.category(chr(c)) in ("Cc", "Cf", "Zl", "Zp")}
    assert listed == expected and SERVED == ESTIMATES
