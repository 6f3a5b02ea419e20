"""``convoy serial`` on a pty whose firmware stops reading: the process reports ``fault`` (the
link, not the encoders), keeps its status, feedback and e-stop latch alive, and exits on SIGTERM
within 2 s, over real zenoh on loopback."""

from __future__ import annotations

import os
import signal
import threading
import time
import tty
from collections.abc import Iterator

import pytest
from agent_helpers import Procs, Watcher
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.messages import EncoderFeedback, EStop, Status, WheelCommand

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

FLEET = "serstall"


class Firmware:
    """The robot's end of the pty: sends E lines at 20 Hz and never reads what the host sends."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        self.path = os.ttyname(self.slave)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._feed, daemon=True)
        self.thread.start()

    def _feed(self) -> None:
        seq = 0
        while not self.stop.wait(0.05):
            seq += 1
            os.write(self.master, f"E {seq} {seq} {seq} {seq * 50}\n".encode())

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for fd in (self.master, self.slave):
            os.close(fd)


@pytest.fixture
def firmware() -> Iterator[Firmware]:
    fw = Firmware()
    try:
        yield fw
    finally:
        fw.close()


def last_status(watcher: Watcher) -> Status | None:
    watcher.poll()
    recs = watcher.status.get("driver-L")
    return recs[-1].message if recs else None


def test_a_stalled_link_is_a_fault_and_sigterm_still_ends_the_driver(
    tmp_path: object, firmware: Firmware
) -> None:
    watcher = Watcher(FLEET)
    procs = Procs(tmp_path)  # type: ignore[arg-type]
    try:
        enc = watcher.bus.subscribe(
            keys.encoder_key(FLEET, "L"), EncoderFeedback, mode="queue", maxlen=100_000
        )
        proc = procs.spawn(
            "serial", "serial", "--fleet", FLEET, *watcher.connect_args(), "--robot", "L",
            "--port", firmware.path, "--tty-raw",
        )  # fmt: skip
        pub = watcher.bus.publisher(keys.cmd_key(FLEET, "L"))

        def faulted() -> bool:
            procs.check_running("serial")
            for _ in range(10):  # about 500 commands a second: the pty fills in well under 1 s
                pub.put(WheelCommand(left=1.0, right=1.0, ttl=30.0))
            st = last_status(watcher)
            return st is not None and st.state == "fault" and "not draining" in st.detail

        watcher.wait(faulted, 60, "the driver to report the stalled link")
        # The loop goes on: feedback keeps coming and the status heartbeat too.
        enc.drain()
        n_status = len(watcher.status["driver-L"])
        watcher.wait(lambda: len(enc.drain()) > 0, 5, "feedback during the stall")
        watcher.wait(lambda: len(watcher.status["driver-L"]) > n_status + 1, 5, "status")
        watcher.bus.publish(keys.estop_key(FLEET), EStop(reason="stall", estop_id=91), QoS.COMMAND)

        def latched() -> bool:
            st = last_status(watcher)
            return st is not None and 91 in st.latches

        watcher.wait(latched, 10, "the e-stop latched during the stall")
        t0 = time.monotonic()
        procs.signal("serial", signal.SIGTERM)
        proc.wait(timeout=10)
        took = time.monotonic() - t0
        print(f"convoy serial on a stalled pty: exited {took:.2f} s after SIGTERM")
        assert proc.returncode == 0, procs.log("serial")
        assert took < 2.0, took
        assert "Traceback" not in procs.log("serial")
    finally:
        procs.close()
        watcher.close()
