"""The OpenAPI document is the service's contract: Schemathesis, every check, against a real server
process (bounded examples), with and without a token."""
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from servers import ROBOT_TEXT, ROWS, Server

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
# Which robot file (TOML text) or which measurement row is valid cannot be said in JSON Schema, so a
# schema-valid body may be refused with 400 naming the problem; every other expectation is the default.
CONFIG = """
[parameters]
sid = "{sid}"

[checks.positive_data_acceptance]
expected-statuses = ["2xx", "400", "401", "404", "409"]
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
            assert c.post(f"/sessions/{sid}/configurations", json={"configurations": ROWS[:3]}).status_code == 200
            spec = c.get("/openapi.json").json()
        statuses = {s for path in spec["paths"].values() for op in path.values() for s in op["responses"]}
        assert statuses == {"200", "201", "400", "401", "404", "409", "413", "503"}
        (tmp_path / "schemathesis.toml").write_text(CONFIG.format(sid=sid))
        cmd = [str(SCHEMATHESIS), "--config-file", str(tmp_path / "schemathesis.toml"), "run", f"{server.url}/openapi.json",
               "--checks", "all", "--max-examples", "10", "--workers", "1", "--seed", "1", "--request-timeout", "60"]
        if token:
            cmd += ["-H", f"Authorization: Bearer {token}"]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
        assert run.returncode == 0, run.stdout[-6000:]
        assert " passed" in run.stdout and "failure" not in run.stdout.split("SUMMARY")[-1].lower()
    finally:
        server.stop()
