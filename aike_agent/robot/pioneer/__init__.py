"""The Pioneer serial driver (PSOS / P2OS / ARCOS, MobileSim) and its emulator.

``PioneerRobot.connect(url)`` gives a ``Robot``; ``protocol`` holds the pure codec; the emulator
(``aike_agent.robot.pioneer.emulator``, imported on demand) serves the robot's side of the
protocol backed by ``SimRobot``.
"""

from __future__ import annotations

from aike_agent.robot.pioneer.driver import PioneerConfig, PioneerRobot, RobotInfo
from aike_agent.robot.pioneer.protocol import (
    TABLES,
    Command,
    ConversionTable,
    PacketReader,
    ProtocolError,
    table_for,
)

__all__ = [
    "TABLES",
    "Command",
    "ConversionTable",
    "PacketReader",
    "PioneerConfig",
    "PioneerRobot",
    "ProtocolError",
    "RobotInfo",
    "table_for",
]
