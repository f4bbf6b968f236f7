"""MAVLink output for robots on ArduPilot or PX4: a Pose becomes VISION_POSITION_ESTIMATE, the
deck and the confidence travel alongside as NAMED_VALUE_INT "DECK" / NAMED_VALUE_FLOAT "VPR_CONF".

Frames (stated once, used everywhere here):
- Ship frame: right-handed, z up; x toward the bow, y toward port (as the map), metres.
  heading_deg is clockwise seen from above from ship +x.
- MAVLink local frame (MAV_FRAME_LOCAL_NED, the ship standing in for the earth):
  north = ship +x (bow), east = ship -y (starboard), down = ship -z.
  Hence x_ned = x, y_ned = -y, z_ned = -deck height, yaw_ned = heading (clockwise from north),
  in radians wrapped to (-pi, pi].
- The dataset's deck Y offsets (L0 -75 m, L1 -25 m, ...) keep decks apart in plan view; an
  autopilot must not see a 50 m jump on a staircase, so pass `deck_y_offsets` to subtract them and
  `deck_heights` to give z. reset_counter goes up on every deck change and every recovery from
  lost, so the EKF resets instead of fusing a jump.

Autopilot parameters: see firmware_bridge/PROTOCOL.md, section "MAVLink".
"""
from __future__ import annotations

import math
import time

from proteus_edge.core.errors import UserError
from proteus_edge.firmware_bridge.protocol import Pose, Status

MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY = 197
_COV_XX, _COV_YY, _COV_ZZ, _COV_RR, _COV_PP, _COV_YAWYAW = 0, 6, 11, 15, 18, 20


def ship_to_ned(x: float, y: float, z: float, heading_deg: float | None):
    """Ship frame (x bow, y port, z up; heading clockwise from +x) -> NED and yaw in radians
    (NaN when the heading is unknown)."""
    if heading_deg is None:
        yaw = math.nan
    else:
        yaw = math.radians(heading_deg % 360.0)
        if yaw > math.pi:
            yaw -= 2 * math.pi
    return x, -y, -z, yaw


class MavlinkOutput:
    """Sends poses to an autopilot over a pymavlink connection string: 'udpout:127.0.0.1:14550',
    'tcp:host:5760', '/dev/ttyUSB0@921600' (serial, @baud optional)."""

    def __init__(self, connection: str, *, source_system: int = 1,
                 source_component: int = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
                 deck_y_offsets: dict[int, float] | None = None,
                 deck_heights: dict[int, float] | None = None,
                 pos_sigma_m: float = 0.3, yaw_sigma_deg: float = 5.0,
                 send_coarse: bool = True, baud: int = 921600):
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import common as mavlink2

        device, sep, tail = connection.rpartition("@")
        if sep and tail.isdigit():
            connection, baud = device, int(tail)
        try:
            self.conn = mavutil.mavlink_connection(connection, baud=baud,
                                                   source_system=source_system,
                                                   source_component=source_component)
        except Exception as exc:  # pymavlink raises plain Exceptions and OSErrors
            raise UserError(f"cannot open MAVLink connection {connection!r}: {exc}") from None
        # Our own MAVLink 2 encoder (covariance and reset_counter are MAVLink 2 extensions),
        # writing through the connection, without touching pymavlink's global dialect state.
        self.mav = mavlink2.MAVLink(self.conn, srcSystem=source_system,
                                    srcComponent=source_component)
        self.deck_y_offsets = dict(deck_y_offsets or {})
        self.deck_heights = dict(deck_heights or {})
        self.pos_sigma_m = pos_sigma_m
        self.yaw_sigma_deg = yaw_sigma_deg
        self.send_coarse = send_coarse
        self.reset_counter = 0
        self._last_deck: int | None = None
        self._was_lost = False
        self._last_heartbeat = -math.inf
        self.sent = 0

    def messages(self, pose: Pose) -> list:
        """The MAVLink messages for one pose (no I/O). A lost pose, or a coarse one when
        send_coarse is False, gives no VISION_POSITION_ESTIMATE, only DECK and VPR_CONF."""
        m = self.mav
        out = []
        deck_changed = pose.deck is not None and self._last_deck not in (None, pose.deck)
        usable = pose.status == Status.OK or (pose.status == Status.COARSE and self.send_coarse)
        if usable and math.isfinite(pose.x) and math.isfinite(pose.y):
            if deck_changed or self._was_lost:
                self.reset_counter = (self.reset_counter + 1) & 0xFF
            y_local = pose.y - self.deck_y_offsets.get(pose.deck, 0.0)
            z = self.deck_heights.get(pose.deck, 0.0)
            n, e, d, yaw = ship_to_ned(pose.x, y_local, z, pose.heading_deg)
            out.append(m.vision_position_estimate_encode(
                pose.t_us, n, e, d, 0.0, 0.0, yaw, self._covariance(pose), self.reset_counter))
            self._was_lost = False
        elif pose.status == Status.LOST:
            self._was_lost = True
        if pose.deck is not None:
            self._last_deck = pose.deck
        t_ms = (pose.t_us // 1000) & 0xFFFFFFFF
        out.append(m.named_value_int_encode(t_ms, b"DECK", -1 if pose.deck is None else pose.deck))
        conf = 0.0 if pose.status == Status.LOST else float(pose.confidence)
        out.append(m.named_value_float_encode(t_ms, b"VPR_CONF", conf))
        return out

    def _covariance(self, pose: Pose) -> list[float]:
        """Upper triangle of the 6x6 pose covariance (x y z roll pitch yaw), row-major."""
        sigma = self.pos_sigma_m / max(float(pose.confidence), 0.05)
        if pose.status == Status.COARSE:
            sigma *= 3.0       # stage-1 only: the nearest reference, not the regressed position
        cov = [0.0] * 21
        cov[_COV_XX] = cov[_COV_YY] = sigma * sigma
        cov[_COV_ZZ] = 1.0 if pose.deck in self.deck_heights else 1e4
        cov[_COV_RR] = cov[_COV_PP] = 1e4        # roll and pitch are not estimated
        cov[_COV_YAWYAW] = (math.radians(self.yaw_sigma_deg) ** 2
                            if pose.heading_deg is not None else 1e4)
        return cov

    def heartbeat(self):
        from pymavlink.dialects.v20 import common as mavlink2
        return self.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                         mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mavlink2.MAV_STATE_ACTIVE)

    def send(self, pose: Pose) -> list:
        """Send the pose's messages (and a MAVLink HEARTBEAT once a second); returns them."""
        msgs = self.messages(pose)
        now = time.monotonic()
        if now - self._last_heartbeat >= 1.0:
            msgs.insert(0, self.heartbeat())
            self._last_heartbeat = now
        for msg in msgs:
            self.mav.send(msg)
        self.sent += len(msgs)
        return msgs

    def close(self) -> None:
        self.conn.close()
