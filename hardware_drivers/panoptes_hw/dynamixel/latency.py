"""The FTDI latency timer: the USB-serial chip holds received bytes up to this long (16 ms by
default) before sending them to the host, which makes every status packet late. ROBOTIS and the
RoboPanoptes authors set it to 1 ms."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)

UDEV_RULE = 'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{latency_timer}="1"'


@dataclass(frozen=True, kw_only=True, slots=True)
class LatencyTimerCheck:
    port: str
    device: str  # the kernel's name, e.g. ttyUSB0
    value_ms: int | None  # None: the port has no latency timer (not an FTDI USB-serial adapter)
    expected_ms: int
    sysfs_path: str

    @property
    def ok(self) -> bool:
        return self.value_ms is None or self.value_ms <= self.expected_ms

    @property
    def message(self) -> str:
        if self.value_ms is None:
            return f"{self.port} ({self.device}) has no FTDI latency timer (not a USB-serial adapter); nothing to set"
        if self.ok:
            return f"{self.port} ({self.device}): FTDI latency timer {self.value_ms} ms (ok)"
        return (
            f"{self.port} ({self.device}): FTDI latency timer is {self.value_ms} ms, so every sync read waits up to "
            f"{self.value_ms} ms for its status packets. Set it to {self.expected_ms} ms now with "
            f"`echo {self.expected_ms} | sudo tee {self.sysfs_path}` (lasts until the adapter is unplugged), or for "
            f"good with the udev rule {UDEV_RULE!r} in /etc/udev/rules.d/99-dynamixel.rules "
            "(see hardware_drivers/README.md, 'Latency timer')."
        )


def check_latency_timer(port: str, expected_ms: int = 1, sysfs_root: str | os.PathLike = "/sys") -> LatencyTimerCheck:
    """Read the adapter's latency timer; a value above ``expected_ms`` is logged as a warning."""
    device = os.path.basename(os.path.realpath(port))
    path = Path(sysfs_root) / "bus" / "usb-serial" / "devices" / device / "latency_timer"
    value = int(path.read_text().strip()) if path.exists() else None
    check = LatencyTimerCheck(port=port, device=device, value_ms=value, expected_ms=expected_ms, sysfs_path=str(path))
    if not check.ok:
        logger.warning(check.message)
    return check
