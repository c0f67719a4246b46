"""The protocol core stays free of I/O (krang_hw/frames.py says which modules): it imports
no socket, can, zenoh, asyncio, threading or time, so tests drive it with bytes alone."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PURE = ["frames", "scaling", "canopen_codec", "amc_codec", "dmu_codec", "ds402", "startup",
        "imu_stream", "torque", "protocol", "virtual/devices", "app/feed"]
FORBIDDEN = {"socket", "can", "zenoh", "asyncio", "threading", "time", "select", "selectors"}
ROOT = Path(__file__).resolve().parents[2] / "krang_hw"
# the estimator's run-time path too: online and in replay it must read no clock and no bus
ESTIMATOR = ["ekf", "ekf_kernel", "kane_kernel", "imu_kinematics", "model", "online", "readings"]


@pytest.mark.parametrize("name", PURE + [f"../estimator/{n}" for n in ESTIMATOR])
def test_module_is_sans_io(name: str) -> None:
    tree = ast.parse((ROOT / f"{name}.py").read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert not imported & FORBIDDEN, f"{name} imports {imported & FORBIDDEN}"
