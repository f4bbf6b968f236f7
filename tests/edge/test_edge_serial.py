"""The serial feed on real pseudo-terminals: frames decoded on the far end, a non-reading far
end never blocks the sender, an unplugged port is reopened in the background, 1 Hz heartbeat."""
from __future__ import annotations

import os
import select
import time
import tty

import pytest

from proteus_edge.edge.serial_out import SerialFeed
from proteus_edge.core.errors import UserError
from proteus_edge.firmware_bridge import protocol


def _pty():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def _read_for(fd, seconds: float, decoder) -> list:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        r, _, _ = select.select([fd], [], [], 0.05)
        if r:
            try:
                data = os.read(fd, 4096)
            except OSError:
                break
            out.extend(decoder.feed(data))
    return out


def _wait(cond, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_serial_feed_takes_port_and_baud_from_its_url():
    """The --serial value is parsed by firmware_bridge.link.parse_serial_url (tested there);
    a bad baud is refused before any port is opened."""
    feed = SerialFeed("loop://@57600")
    try:
        assert (feed.port_name, feed.baud) == ("loop://", 57600)
    finally:
        feed.close(flush_s=0.0)
    with pytest.raises(UserError, match="not a number"):
        SerialFeed("/dev/ttyUSB0@fast")


def test_poses_arrive_in_order_over_a_pty_with_heartbeats():
    master, slave, path = _pty()
    links = []
    feed = SerialFeed(path, heartbeat_s=0.3, software_version="0.1.0", bundle_version="b123",
                      on_link_change=links.append)
    try:
        for i in range(20):
            feed.send_pose(1000 + i, 1.25 * i, 25.0 - i, deck=2, heading_deg=None,
                           confidence=0.8, status="ok", latency_ms=12.0)
        msgs = _read_for(master, 1.0, protocol.StreamDecoder())
    finally:
        feed.close()
        os.close(master)
        os.close(slave)
    poses = [m for m in msgs if isinstance(m, protocol.Pose)]
    beats = [m for m in msgs if isinstance(m, protocol.Heartbeat)]
    assert [p.t_us for p in poses] == [1000 + i for i in range(20)]
    assert poses[7].x == pytest.approx(8.75) and poses[7].y == pytest.approx(18.0)
    assert poses[7].deck == 2 and poses[7].status == protocol.Status.OK
    assert len(beats) >= 3 and beats[0].bundle_version == "b123"
    assert links[0]["state"] == "open"
    assert feed.stats["frames_sent"] == 20 and feed.stats["frames_dropped"] == 0


def test_a_far_end_that_never_reads_does_not_block_the_sender():
    master, slave, path = _pty()
    feed = SerialFeed(path, queue_frames=8, write_timeout_s=0.05)
    try:
        start = time.monotonic()
        for i in range(5000):          # far more than the pty buffer holds
            feed.send_pose(i, 1.0, 2.0, 0, None, 1.0, "ok", 1.0)
        enqueue_s = time.monotonic() - start
        assert _wait(lambda: feed.stats["frames_dropped"] > 0, 5.0)
    finally:
        feed.close(flush_s=0.2)
        os.close(master)
        os.close(slave)
    assert feed.stats["frames_queued"] == 5000
    assert feed.stats["frames_sent"] + feed.stats["frames_dropped"] <= 5000
    assert enqueue_s < 5.0      # 5000 sends returned; a blocking writer would hang on a full pty


def test_unplugged_port_is_reopened_in_the_background(tmp_path):
    link_path = tmp_path / "ttyEDGE"
    master, slave, pts = _pty()
    os.symlink(pts, link_path)
    links = []
    feed = SerialFeed(str(link_path), heartbeat_s=0.2, reopen_s=0.1,
                      on_link_change=links.append)
    try:
        assert _wait(lambda: feed.link == "open", 2.0)
        feed.send_pose(1, 1.0, 1.0, 1, None, 1.0, "ok", 1.0)
        first = _read_for(master, 0.5, protocol.StreamDecoder())
        assert any(isinstance(m, protocol.Pose) for m in first)
        # unplug: the pty disappears
        os.close(master)
        os.close(slave)
        os.unlink(link_path)
        for i in range(10):       # the loop goes on sending while the port is gone
            feed.send_pose(100 + i, 1.0, 1.0, 1, None, 1.0, "ok", 1.0)
            time.sleep(0.05)
        assert _wait(lambda: feed.link == "disconnected", 3.0)
        # plug back in: a new pty at the same path
        master, slave, pts = _pty()
        os.symlink(pts, link_path)
        assert _wait(lambda: feed.link == "open", 3.0)
        feed.send_pose(999, 3.0, 4.0, 1, None, 1.0, "lost", 1.0)
        again = _read_for(master, 1.0, protocol.StreamDecoder())
    finally:
        feed.close()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass
    assert [m.t_us for m in again if isinstance(m, protocol.Pose)] == [999]
    assert any(isinstance(m, protocol.Heartbeat) for m in again)   # heartbeats resume too
    states = [l["state"] for l in links]
    assert states[:3] == ["open", "disconnected", "open"]
    assert feed.stats["reconnects"] == 1 and feed.stats["frames_dropped"] >= 1


def test_inbound_commands_are_decoded_for_the_runtime():
    master, slave, path = _pty()
    feed = SerialFeed(path)
    try:
        assert _wait(lambda: feed.link == "open", 2.0)   # pyserial flushes input on open
        enc = protocol.Encoder(first_seq=40)
        os.write(master, b"\x13\x37garbage\x00" + enc.encode(protocol.ResetHistory()))
        assert _wait(lambda: feed.stats["commands"] == 1, 2.0)
        commands = feed.poll_commands()
    finally:
        feed.close()
        os.close(master)
        os.close(slave)
    assert len(commands) == 1 and isinstance(commands[0], protocol.ResetHistory)
    assert commands[0].seq == 40


@pytest.mark.parametrize("rate, sent, taken, limited, dropped", [
    (20, 200, 20, 180, 0),        # a storm: 20 a second are taken, the rest dropped, counted
    (1000, 100, 64, 0, 36),       # under the limit but never polled: the queue keeps 64
])
def test_inbound_commands_are_rate_limited_and_queue_drops_counted(rate, sent, taken, limited,
                                                                   dropped):
    master, slave, path = _pty()
    feed = SerialFeed(path, command_rate=rate)
    try:
        assert _wait(lambda: feed.link == "open", 2.0)
        enc = protocol.Encoder()
        os.write(master, b"".join(enc.encode(protocol.ResetHistory()) for _ in range(sent)))
        assert _wait(lambda: feed.stats["commands"] == sent, 3.0)
        commands = feed.poll_commands()
    finally:
        feed.close()
        os.close(master)
        os.close(slave)
    assert len(commands) == taken
    assert feed.stats["commands_rate_limited"] == limited
    assert feed.stats["commands_dropped"] == dropped


@pytest.mark.parametrize("baud", [9600, 115200])
def test_the_pose_rate_a_line_carries(baud):
    """(3/4 of baud / 10 bits - a 47-byte heartbeat a second) / 33-byte POSE frames
    (PROTOCOL.md's sizes): 20.4 Hz at 9600 baud, the "about 20 Hz" PROTOCOL.md advises."""
    feed = SerialFeed(f"loop://@{baud}")
    try:
        assert feed.max_pose_rate_hz() == pytest.approx((0.75 * baud / 10 - 47) / 33)
    finally:
        feed.close(flush_s=0.0)


def test_loop_url_round_trip():
    feed = SerialFeed("loop://", heartbeat_s=10.0)
    try:
        feed.send_pose(5, 1.0, 2.0, 3, 90.0, 0.5, "coarse", 7.0)
        assert _wait(lambda: feed.stats["frames_sent"] == 1, 2.0)
    finally:
        feed.close()
    assert feed.link == "closed"
