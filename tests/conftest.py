"""Test-session hooks shared by every test folder."""

from __future__ import annotations

import os

# The tests run side by side (pytest-xdist): no test may ask for SCHED_FIFO, or one test's real-time tracker
# processes starve another test's simulated robot (Linux here grants real-time threads the whole CPU), whose
# link then reports it silent. Inherited by every process a test starts. tests/runtime/test_scheduling.py
# checks the real-time request itself, on a thread that only sleeps.
os.environ["ECHOGUIDE_REALTIME"] = "0"


def pytest_terminal_summary(terminalreporter):
    """Print the OpenIGTLink C++ interop counts (tests/stream/test_igtl_cpp_interop.py), also under xdist."""
    rows = []
    for report in terminalreporter.stats.get("passed", []):
        props = dict(getattr(report, "user_properties", ()))
        if "igtl_cpp_messages" in props:
            rows.append((report.nodeid.split("::")[-1], props["igtl_cpp_messages"], props["igtl_cpp_crc_failures"]))
    if rows:
        terminalreporter.section("OpenIGTLink reference C++ library interop")
        for name, messages, crc in rows:
            crc_text = "not counted (received by an echoguide command)" if crc is None else crc
            terminalreporter.write_line(f"{name}: {messages} messages exchanged, CRC failures: {crc_text}")
        checked = [r for r in rows if r[2] is not None]
        terminalreporter.write_line(
            f"total: {sum(r[1] for r in rows)} messages exchanged; CRC failures in what the reference library "
            f"received: {sum(r[2] for r in checked)} (counted in {len(checked)} of {len(rows)} tests)")
