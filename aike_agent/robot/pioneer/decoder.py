"""What the robot's packets say, decoded with the units of the robot that sent them.

``SipDecoder`` is the pure half of the driver: it takes the SYNC2 identity (which picks the
conversion table, and tells a vendor simulator from a robot) and then every payload the robot
sends, and keeps the odometry, the latest reading of each sonar, the raw SIP and counters. No
I/O and no threads, so a recorded session can be decoded packet by packet in a test.

Per robot (pioneer-protocol.md and the AMRISim recordings):

- MobileSim and AMRISim report wheel velocities in plain mm/s; a real Pioneer 1 divides them
  by its VelConv (2.5332);
- "no echo" is 5000 mm on robots and MobileSim, and exactly the sonar's maximum range,
  3500 mm, on AMRISim's Pioneer 1: such a reading is no reading (``range_m`` None);
- AMRISim's Pioneer 1 has its side sonars at +-130 mm (``protocol.AMRISIM_PION1_SONARS``).
"""

from __future__ import annotations

import logging
import math

from aike_agent.robot.base import SONAR_MAX_RANGE_M, SonarReading, SonarSpec
from aike_agent.robot.pioneer import protocol as p
from aike_agent.robot.pioneer.protocol import ConversionTable

log = logging.getLogger(__name__)


class SipDecoder:
    """Decodes one robot's packets (see the module docstring)."""

    def __init__(
        self,
        start_heading_rad: float = math.pi / 2,
        sip_period_s: float = 0.1,
        max_range_m: float = SONAR_MAX_RANGE_M,
    ) -> None:
        self.start_heading_rad = start_heading_rad
        self.sip_period_s = sip_period_s
        self.max_range_m = max_range_m
        self.name = self.robot_class = self.subclass = ""
        self.simulator: str | None = None  # "MobileSim", "AMRISim" or None (a robot)
        self.table: ConversionTable = p.PIONEER1
        self.sonars: tuple[SonarSpec, ...] = self.table.sonars
        self.vel_conv = self.table.vel_conv
        self.no_echo_mm = p.NO_ECHO_MM
        self.odometer = p.Odometer(self.table, start_heading_rad)
        self.latest: dict[int, SonarReading] = {}
        self.sip_count = 0
        self.last_sip: p.SIP | None = None
        self.last_simstat: p.SimStat | None = None
        self.bad_sips = 0
        self.unknown_packets = 0
        self.simstats = 0
        self.sonarless_sips = 0  # SIPs whose count claimed readings they did not carry

    # --- identity ------------------------------------------------------------------------------
    def set_model(self, name: str, cls: str, sub: str, forced: str | None = None) -> None:
        """Take the SYNC2 strings; ``forced`` names a conversion table to use instead."""
        self.name, self.robot_class, self.subclass = name, cls, sub
        table = p.table_for(forced or sub)
        if table is None:
            guess = p.PIONEER1 if sub.lower().startswith(("pion", "psos")) else p.P3DX
            log.warning("unknown robot subclass %r: using the %s table", sub, guess.name)
            table = guess
        self.table = table
        self.simulator = p.SIMULATOR_NAMES.get(name.strip().lower())
        # the vendor's simulators report wheel velocities in plain mm/s (pioneer-protocol.md)
        self.vel_conv = 1.0 if self.simulator else table.vel_conv
        amrisim_p1 = self.simulator == "AMRISim" and table is p.PIONEER1
        self.no_echo_mm = p.AMRISIM_PION1_NO_ECHO_MM if amrisim_p1 else p.NO_ECHO_MM
        self.sonars = p.AMRISIM_PION1_SONARS if amrisim_p1 else table.sonars
        self.odometer = p.Odometer(table, self.start_heading_rad)
        self.latest.clear()

    # --- packets -------------------------------------------------------------------------------
    def handle(self, payload: bytes) -> bool:
        """Take one payload from the robot; True when it was a SIP that updated the state."""
        kind = payload[0]
        if kind == p.SIMSTAT_PACKET:
            try:
                self.last_simstat = p.parse_simstat(payload)
                self.simstats += 1
            except p.ProtocolError as exc:
                self.unknown_packets += 1
                log.debug("unreadable SIMSTAT: %s", exc)
            return False
        if kind not in p.SIP_TYPES:
            if kind not in (0, 1, 2, p.CONFIG_PACKET):
                self.unknown_packets += 1
            return False
        try:
            sip = p.parse_sip(payload)
        except p.ProtocolError as exc:
            self.bad_sips += 1
            log.debug("dropped a SIP: %s", exc)
            return False
        self.sonarless_sips += sip.sonars_missing
        self.sip_count += 1
        clock = self.sip_count * self.sip_period_s
        self.odometer.update(sip.x_raw, sip.y_raw, sip.th_raw)
        nsonar = len(self.sonars)
        for idx, raw in sip.sonars:
            if idx < nsonar:
                self.latest[idx] = SonarReading(idx, self.range_m(raw), clock)
        self.last_sip = sip
        return True

    def range_m(self, raw: int) -> float | None:
        """A raw sonar value in metres, None for "no echo" (within one unit of the robot's
        no-echo value, or beyond the range the mapper trusts)."""
        mm = raw * self.table.range_conv
        limit = min(self.no_echo_mm, self.max_range_m * 1000.0) - self.table.range_conv
        return None if mm >= limit else mm / 1000.0

    def wheel_velocities_mm_s(self) -> tuple[float, float]:
        """(left, right) wheel velocities of the latest SIP, mm/s."""
        sip = self.last_sip
        if sip is None:
            return 0.0, 0.0
        return sip.left_vel_raw * self.vel_conv, sip.right_vel_raw * self.vel_conv


__all__ = ["SipDecoder"]
