"""Schemathesis hooks of tests/test_contract.py: what a robot file is. The OpenAPI document declares
a session's robot as a string of format "factorgraph-cal-robot" (the README's TOML robot format,
which JSON Schema cannot state); this teaches the fuzzer that format with the bundled robot files."""

from pathlib import Path

import schemathesis
from hypothesis import strategies as st

DATA = Path(__file__).resolve().parent.parent / "data"
ROBOTS = [(DATA / "reelax8" / "robot.toml").read_text(), (DATA / "reelax8.toml").read_text()]

schemathesis.openapi.format("factorgraph-cal-robot", st.sampled_from(ROBOTS))
