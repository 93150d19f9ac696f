"""MAVLink 2 signing over real UDP, against pymavlink's own signing (``setup_signing``, its signature
check on our packets) and MAVProxy's signing module; the key file and its command line."""

import hashlib
import os
import shutil
import socket
import stat
import subprocess
import sys
import time

import pytest

from mavlink_helpers import free_udp_ports, wait  # sets MAVLINK20 first
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ML

from flightstack.vehicle.params import load_vehicle
from sitl.cli import main
from sitl.serve import ServeConfig, SitlServer
from repo import TOOLS

#: The spec's epoch, 2015-01-01 00:00:00 UTC, as a Unix time (written out, not computed by our code).
EPOCH_2015 = 1420070400
UNITS_PER_S = 100_000
NO_ANSWER_S = 1.5                 # how long a rejected request waits for an answer that must not come
PARAM = "MPC_XY_CRUISE"


def keygen(path, *extra) -> bytes:
    assert main(["keygen", str(path), *extra]) == 0
    return path.read_bytes()


def serve(tmp_path, key_path, signed_only: bool):
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    cfg = ServeConfig(speed=4.0, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api, api_local_port=api_local,
                      tlog=str(tmp_path / "sitl.tlog"), signing_key=str(key_path), signed_only=signed_only)
    server = SitlServer(load_vehicle(), cfg)
    server.start()
    return server


def connect(port: int, key: bytes | None = None, **signing):
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="common")
    if key is not None:
        # allow_unsigned_callback None: pymavlink drops every packet of ours it cannot verify.
        conn.setup_signing(key, sign_outgoing=True, **signing)
    wait(conn, "HEARTBEAT")
    return conn


def param_set(conn, value: float):
    conn.mav.param_set_send(1, 1, PARAM.encode(), value, ML.MAV_PARAM_TYPE_REAL32)


def no_answer(conn, msg_type) -> bool:
    return conn.recv_match(type=msg_type, blocking=True, timeout=NO_ANSWER_S) is None


def signature_block(msg) -> tuple[int, int]:
    """(link id, timestamp) of a received packet's signature block."""
    buf = bytes(msg.get_msgbuf())
    assert msg.get_header().incompat_flags & ML.MAVLINK_IFLAG_SIGNED, "packet not signed"
    block = buf[-ML.MAVLINK_SIGNATURE_BLOCK_LEN:]
    return block[0], int.from_bytes(block[1:7], "little")


@pytest.fixture(scope="module")
def signed_only(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("signed")
    key = keygen(tmp / "key.bin")
    server = serve(tmp, tmp / "key.bin", signed_only=True)
    yield server, key
    server.stop()


def test_unsigned_writes_rejected_and_counted_while_telemetry_flows(signed_only, monkeypatch):
    server, _ = signed_only
    conn = connect(server.config.gcs_port)
    setpoints = []
    monkeypatch.setattr(server.commander, "offboard_setpoint", lambda *a, **k: setpoints.append(a))
    try:
        before = dict(server.bridge.counters)
        value = server.params.get(PARAM).value
        conn.mav.command_long_send(1, 1, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert no_answer(conn, "COMMAND_ACK")
        param_set(conn, value + 1.0)
        assert no_answer(conn, "PARAM_VALUE")
        conn.mav.mission_count_send(1, 1, 3, ML.MAV_MISSION_TYPE_MISSION)
        assert no_answer(conn, "MISSION_REQUEST_INT")
        conn.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, 0b110111111000, 0, 0, -5,
                                                    0, 0, 0, 0, 0, 0, 0, 0)
        for msg_type in ("HEARTBEAT", "ATTITUDE", "HEARTBEAT"):          # telemetry still flows, signed
            signature_block(wait(conn, msg_type, timeout=3.0))
        after = server.bridge.counters
        assert after["rx_rejected_unsigned"] - before.get("rx_rejected_unsigned", 0) == 4
        assert not server.commander.armed and server.params.get(PARAM).value == value
        assert server.bridge.missions.upload is None and setpoints == []
    finally:
        conn.close()


def test_signed_client_commands_and_verifies_our_signatures(signed_only):
    server, key = signed_only
    conn = connect(server.config.gcs_port, key)
    try:
        hb = wait(conn, "HEARTBEAT")
        assert hb.get_signed()                      # pymavlink verified our signature
        value = server.params.get(PARAM).value + 0.5
        param_set(conn, value)
        echo = wait(conn, "PARAM_VALUE", lambda m: m.param_id == PARAM, timeout=3.0)
        assert echo.get_signed() and echo.param_value == pytest.approx(value)
        assert server.params.get(PARAM).value == pytest.approx(value)
        ack = conn.mav.command_long_send(1, 1, ML.MAV_CMD_REQUEST_MESSAGE, 0,
                                         ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        ack = wait(conn, "COMMAND_ACK", lambda m: m.command == ML.MAV_CMD_REQUEST_MESSAGE, timeout=3.0)
        assert ack.result == ML.MAV_RESULT_ACCEPTED
        assert any(stream[0] == 255 for stream in server.bridge.signing.streams)
    finally:
        conn.close()


def test_timestamps_follow_the_spec_and_link_ids_differ(signed_only):
    server, key = signed_only
    gcs, api = connect(server.config.gcs_port, key), connect(server.config.api_port, key)
    try:
        stamps = {}
        now = (time.time() - EPOCH_2015) * UNITS_PER_S
        for name, conn in (("gcs", gcs), ("api", api)):
            blocks = [signature_block(wait(conn, ["HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED"])) for _ in range(30)]
            ids = {b[0] for b in blocks}
            assert len(ids) == 1, ids
            ts = [b[1] for b in blocks]
            assert all(b > a for a, b in zip(ts, ts[1:])), "timestamps must increase"
            assert abs(ts[0] - now) < 5 * UNITS_PER_S, (ts[0], now)
            stamps[name] = (ids.pop(), ts)
        assert stamps["gcs"][0] != stamps["api"][0]
    finally:
        gcs.close()
        api.close()


def test_replay_rejected(signed_only):
    server, key = signed_only
    conn = connect(server.config.gcs_port, key)
    try:
        base = server.params.get(PARAM).value
        first = conn.mav.param_set_encode(1, 1, PARAM.encode(), base + 0.25, ML.MAV_PARAM_TYPE_REAL32).pack(conn.mav)
        conn.write(first)
        wait(conn, "PARAM_VALUE", lambda m: m.param_value == pytest.approx(base + 0.25), timeout=3.0)
        param_set(conn, base + 0.75)
        wait(conn, "PARAM_VALUE", lambda m: m.param_value == pytest.approx(base + 0.75), timeout=3.0)
        replays = server.bridge.counters["rx_signature_replay"]
        conn.write(first)                           # the same bytes again: a replay
        assert no_answer(conn, "PARAM_VALUE")
        assert server.bridge.counters["rx_signature_replay"] == replays + 1
        assert server.params.get(PARAM).value == pytest.approx(base + 0.75)
    finally:
        conn.close()


def signed_packer(key: bytes, link_id: int, timestamp: int) -> ML.MAVLink:
    """A pymavlink packer that signs (and never receives, so its timestamp stays where it is set)."""
    mav = ML.MAVLink(None, srcSystem=255, srcComponent=0)
    mav.signing.secret_key, mav.signing.sign_outgoing = key, True
    mav.signing.link_id, mav.signing.timestamp = link_id, timestamp
    return mav


@pytest.mark.parametrize("case, counter", [("stale", "rx_signature_stale"), ("wrong key", "rx_bad_signature")])
def test_stale_new_stream_and_wrong_key_rejected(signed_only, case, counter):
    server, key = signed_only
    now = int((time.time() - EPOCH_2015) * UNITS_PER_S)
    mav = (signed_packer(key, 77, now - 120 * UNITS_PER_S) if case == "stale"
           else signed_packer(hashlib.sha256(b"not the key").digest(), 78, now))
    before = server.bridge.counters[counter]
    value = server.params.get(PARAM).value
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.sendto(mav.param_set_encode(1, 1, PARAM.encode(), value + 1.0, ML.MAV_PARAM_TYPE_REAL32).pack(mav),
                    ("127.0.0.1", server.config.gcs_local_port))
        deadline = time.monotonic() + 3.0
        while server.bridge.counters[counter] == before and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server.bridge.counters[counter] == before + 1
        time.sleep(0.2)
        assert server.params.get(PARAM).value == value
    finally:
        sock.close()


def test_forged_timestamp_does_not_lock_a_stream_out(signed_only):
    """A packet with a bad signature and the largest timestamp, on a real stream's (sysid, compid,
    link id), must not raise that stream's timestamp (pymavlink's own check would)."""
    server, key = signed_only
    conn = connect(server.config.gcs_port, key, link_id=90)
    try:
        forger = signed_packer(b"\x01" * 32, 90, (1 << 48) - 2)
        value = server.params.get(PARAM).value
        conn.write(forger.param_set_encode(1, 1, PARAM.encode(), value + 1, ML.MAV_PARAM_TYPE_REAL32).pack(forger))
        assert no_answer(conn, "PARAM_VALUE")
        param_set(conn, value + 0.5)
        wait(conn, "PARAM_VALUE", lambda m: m.param_value == pytest.approx(value + 0.5), timeout=3.0)
    finally:
        conn.close()


def test_optional_mode_and_setup_signing(tmp_path):
    """Without --signed-only unsigned packets are accepted; SETUP_SIGNING only over a signed link."""
    key_path = tmp_path / "key.bin"
    key = keygen(key_path)
    server = serve(tmp_path, key_path, signed_only=False)
    new_key = hashlib.sha256(b"new key").digest()
    try:
        plain = connect(server.config.gcs_port)
        value = server.params.get(PARAM).value
        param_set(plain, value + 0.5)                   # unsigned, accepted in optional mode
        wait(plain, "PARAM_VALUE", lambda m: m.param_value == pytest.approx(value + 0.5), timeout=3.0)
        plain.mav.setup_signing_send(1, 1, list(new_key), int((time.time() - EPOCH_2015) * UNITS_PER_S))
        time.sleep(NO_ANSWER_S)
        assert server.bridge.counters["setup_signing_rejected"] == 1
        assert server.bridge.signing.key == key
        plain.close()

        signed = connect(server.config.gcs_port, key)
        signed.mav.setup_signing_send(1, 1, list(new_key), int((time.time() - EPOCH_2015) * UNITS_PER_S))
        deadline = time.monotonic() + 3.0
        while not server.bridge.counters["setup_signing_accepted"] and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server.bridge.counters["setup_signing_accepted"] == 1
        # Our packets are signed with the new key from now on: the old key no longer verifies them.
        assert no_answer(signed, "HEARTBEAT")
        assert key_path.read_bytes()[:32] == new_key
        assert stat.S_IMODE(os.stat(key_path).st_mode) == 0o600
        signed.close()
        # The new key signs our packets now: a client with it verifies them, one with the old does not.
        new = connect(server.config.gcs_port, new_key)
        assert wait(new, "HEARTBEAT").get_signed()
        new.close()
    finally:
        server.stop()


# -- the key file and the command line --------------------------------------------------------------
def test_keygen_makes_a_private_32_byte_key(tmp_path, capsys):
    path = tmp_path / "key.bin"
    key = keygen(path)
    assert len(key) == 32 and stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert keygen(tmp_path / "other.bin") != key                      # random
    assert main(["keygen", str(path)]) == 2                            # never overwritten silently
    assert keygen(path, "--force") != key


@pytest.mark.parametrize("mode, size, message", [
    (0o644, 32, "accessible by group or others"),
    (0o640, 32, "accessible by group or others"),
    (0o600, 31, "has 31 bytes"),
])
def test_serve_refuses_an_unusable_key_file(tmp_path, capsys, mode, size, message):
    path = tmp_path / "key.bin"
    path.write_bytes(b"k" * size)
    path.chmod(mode)
    assert main(["serve", "--signing-key", str(path), "--signed-only"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_passphrase_key_is_mavproxys(tmp_path):
    signing = pytest.importorskip("MAVProxy.modules.mavproxy_signing")
    key = keygen(tmp_path / "key.bin", "--passphrase", "correct horse")
    assert key == signing.SigningModule.passphrase_to_key(None, "correct horse")


def test_mavproxy_signing_module_interop(tmp_path):
    """MAVProxy with ``signing key PASSPHRASE`` against a signed-only vehicle: it verifies our
    packets (else it never sees a vehicle and sends nothing), and its signed requests are accepted."""
    pytest.importorskip("MAVProxy")
    mavproxy = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    if not os.path.exists(mavproxy):
        pytest.skip("mavproxy.py not installed")
    key_path = tmp_path / "key.bin"
    keygen(key_path, "--passphrase", "interop-test")  # MAVProxy splits on spaces
    server = serve(tmp_path, key_path, signed_only=True)
    home = tmp_path / "home"
    home.mkdir()
    proc = subprocess.Popen(
        [sys.executable, mavproxy, f"--master=udpin:127.0.0.1:{server.config.gcs_port}", "--non-interactive",
         "--cmd=signing key interop-test;", "--default-modules=signing,param,cmdlong",
         f"--state-basedir={tmp_path}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path,
        env={**os.environ, "HOME": str(home)})
    try:
        deadline = time.monotonic() + 30.0
        counters = server.bridge.counters
        # MAVProxy requests parameters only once it has verified a heartbeat of ours.
        while time.monotonic() < deadline and not counters["tx_answers"]:
            time.sleep(0.2)
        assert any(s[0] == 255 for s in server.bridge.signing.streams), dict(counters)
        assert counters["rx_signed"] > 0 and counters["rx_bad_signature"] == 0, dict(counters)
        assert counters["tx_answers"] > 0 and counters["rx_rejected_unsigned"] == 0, dict(counters)
    finally:
        proc.terminate()
        try:
            out = proc.communicate(timeout=10)[0].decode(errors="replace")
        except subprocess.TimeoutExpired:
            proc.kill()
            out = ""
        server.stop()
    assert "Traceback" not in out, out[-2000:]


def test_unsigned_datagram_cannot_redirect_telemetry(signed_only):
    """With signing required, an unsigned heartbeat (let through) from elsewhere does not move the
    link's peer: the vehicle keeps answering the signed ground station."""
    server, key = signed_only
    conn = connect(server.config.gcs_port, key)
    try:
        param_set(conn, server.params.get(PARAM).value)           # a signed packet sets the peer
        wait(conn, "PARAM_VALUE", timeout=3.0)
        peer = server.bridge.links[0].remote
        rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rogue.bind(("127.0.0.1", 0))
        mav = ML.MAVLink(None, srcSystem=200, srcComponent=1)
        rogue.sendto(ML.MAVLink_heartbeat_message(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(mav),
                     ("127.0.0.1", server.config.gcs_local_port))
        time.sleep(0.3)
        assert server.bridge.links[0].remote == peer
        rogue.close()
    finally:
        conn.close()


def test_unsafe_fuzz_burst_against_signed_only_changes_nothing_and_every_protocol_answers(signed_only):
    """10,000 fuzz datagrams with state-changing messages addressed to the vehicle (--unsafe), none
    signed: nothing reaches a handler but HEARTBEAT and radio status, nothing changes, and a signed
    ground station gets every protocol's answer within 1 s after."""
    sys.path.insert(0, str(TOOLS))
    import fuzz_mavlink
    server, key = signed_only
    station = fuzz_mavlink.GroundStation(server.config.gcs_port, 255, key)
    try:
        wait(station.conn, "HEARTBEAT")
        c = server.bridge.counters
        params = {name: server.params.get(name).value for name in server.params.names()}
        mission = list(server.bridge.missions.items)
        before = dict(c)
        datagrams = [d for _, d in fuzz_mavlink.generate(10_000, seed=5, unsafe=True)]
        links = [("127.0.0.1", link.config.local_port) for link in server.bridge.links]
        sent = fuzz_mavlink.blast(datagrams, links, 10_000.0)
        assert sent["sent"] == 10_000
        time.sleep(0.2)
        probes = station.probe()
        assert all(v is not None and v < 1.0 for v in probes.values()), probes
        delta = {k: c[k] - before.get(k, 0) for k in c}
        assert delta["rx_rejected_unsigned"] > 0, delta
        assert delta.get("rx_handler_errors", 0) == 0 and delta.get("setpoints_rejected", 0) == 0, delta
        assert delta.get("commands_refused", 0) == 0 and delta.get("param_set_rejected", 0) == 0, delta
        assert not server.commander.armed and server.bridge.missions.items == mission
        assert {name: server.params.get(name).value for name in server.params.names()} == params
    finally:
        station.close()
