"""MAVLink output, decoded by pymavlink's own MAVLink 2 parser from real UDP datagrams."""
import math
import socket

import pytest

pytest.importorskip("pymavlink", reason="the [mavlink] extra is not installed")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from proteus_edge.core.errors import UserError  # noqa: E402
from proteus_edge.firmware_bridge.mavlink import MavlinkOutput, ship_to_ned  # noqa: E402
from proteus_edge.firmware_bridge.protocol import Pose  # noqa: E402


@pytest.fixture
def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    yield sock
    sock.close()


def receive(sock, n):
    """n MAVLink messages off the socket, through pymavlink's parser (CRC checked)."""
    parser = mavlink2.MAVLink(None)
    out = []
    while len(out) < n:
        out += parser.parse_buffer(sock.recv(2048)) or []
    assert parser.total_receive_errors == 0
    return out


def test_ship_to_ned_convention():
    assert ship_to_ned(3.0, 4.0, 1.5, 0.0) == (3.0, -4.0, -1.5, 0.0)
    assert ship_to_ned(0, 0, 0, 90.0)[3] == pytest.approx(math.pi / 2)     # starboard = east
    assert ship_to_ned(0, 0, 0, 270.0)[3] == pytest.approx(-math.pi / 2)   # port = west
    assert ship_to_ned(0, 0, 0, 180.0)[3] == pytest.approx(math.pi)
    assert math.isnan(ship_to_ned(0, 0, 0, None)[3])


def test_pose_becomes_vision_position_estimate_and_deck(receiver):
    port = receiver.getsockname()[1]
    out = MavlinkOutput(f"udpout:127.0.0.1:{port}", source_system=7,
                        deck_y_offsets={1: -25.0, 2: 25.0}, deck_heights={1: 3.0, 2: 6.0})
    try:
        sent = out.send(Pose(1_234_567, 10.0, -20.0, 1, 90.0, 0.75, "ok", 40))
        assert [m.get_type() for m in sent] == ["HEARTBEAT", "VISION_POSITION_ESTIMATE",
                                                "NAMED_VALUE_INT", "NAMED_VALUE_FLOAT"]
        got = receive(receiver, 4)
    finally:
        out.close()
    hb, vpe, deck, conf = got
    assert hb.get_srcSystem() == 7 and vpe.get_srcComponent() == 197
    assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert vpe.usec == 1_234_567
    # ship (10, -20) on L1 (offset -25): deck-local y = +5 (port) -> east = -5; z = -3 (up 3 m)
    assert (vpe.x, vpe.y, vpe.z) == pytest.approx((10.0, -5.0, -3.0))
    assert vpe.yaw == pytest.approx(math.pi / 2) and vpe.roll == 0.0 and vpe.pitch == 0.0
    sigma = 0.3 / 0.75
    assert vpe.covariance[0] == pytest.approx(sigma ** 2) and vpe.covariance[6] == vpe.covariance[0]
    assert vpe.covariance[11] == 1.0 and vpe.covariance[20] == pytest.approx(math.radians(5) ** 2)
    assert vpe.reset_counter == 0
    assert (deck.name, deck.value, deck.time_boot_ms) == ("DECK", 1, 1234)
    assert conf.name == "VPR_CONF" and conf.value == pytest.approx(0.75)


def test_reset_counter_lost_and_coarse(receiver):
    port = receiver.getsockname()[1]
    out = MavlinkOutput(f"udpout:127.0.0.1:{port}", send_coarse=False)
    try:
        poses = [Pose(1, 1, 1, 0, 10.0), Pose(2, 1, 1, 0, None),       # same deck: no reset
                 Pose(3, 1, 1, 2, 10.0),                                # deck change: reset
                 Pose(4, math.nan, math.nan, None, None, 0.0, "lost"),  # no estimate at all
                 Pose(5, 1, 1, 2, 10.0, 0.5, "coarse"),                 # coarse, not sent
                 Pose(6, 2, 2, 2, 10.0)]                                # back from lost: reset
        types = [[m.get_type() for m in out.send(p)] for p in poses]
        n = sum(len(t) for t in types)
        got = receive(receiver, n)
    finally:
        out.close()
    assert types[3] == ["NAMED_VALUE_INT", "NAMED_VALUE_FLOAT"]
    assert types[4] == ["NAMED_VALUE_INT", "NAMED_VALUE_FLOAT"]
    assert types.count(["HEARTBEAT", "VISION_POSITION_ESTIMATE", "NAMED_VALUE_INT",
                        "NAMED_VALUE_FLOAT"]) == 1                      # one heartbeat a second
    vpes = [m for m in got if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert [v.usec for v in vpes] == [1, 2, 3, 6]
    assert [v.reset_counter for v in vpes] == [0, 0, 1, 2]
    assert math.isnan(vpes[1].yaw) and vpes[1].covariance[20] == 1e4    # heading unknown
    lost_deck = [m for m in got if m.get_type() == "NAMED_VALUE_INT"][3]
    lost_conf = [m for m in got if m.get_type() == "NAMED_VALUE_FLOAT"][3]
    assert lost_deck.value == -1 and lost_conf.value == 0.0


def test_bad_connection_is_a_user_error():
    with pytest.raises(UserError, match="cannot open MAVLink connection"):
        MavlinkOutput("/dev/no-such-autopilot@57600")
