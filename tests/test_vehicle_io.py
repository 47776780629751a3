"""The vehicle host's hardware side: the EM4325 driver against a byte-level model of the chip,
speed from a virtual CAN bus (python-can, a DBC decoded by cantools) and from NMEA, the
tag-writer core, and the whole chain: CAN speed -> signed velocity record -> EM4325 over SPI ->
an emulated RSU reader reading the tag over LLRP -> the RSU decodes the speed."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import cantools
import pytest

from rfidnav.schemas import velocity_block
from rfidnav.schemas.messages import TagMemoryWrite, VehicleOdometry
from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
from rfidnav.services.common.fleet_keys import simulator_keys
from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.core import ReaderBinding, ReaderGatewayCore
from rfidnav.services.reader_gateway.llrp_client import ClientConfig, LLRPClient
from rfidnav.services.vehicle_io.core import TagWriterCore
from rfidnav.services.vehicle_io.em4325 import Command, Em4325, Em4325Error, Em4325Model, MemoryMap
from rfidnav.services.vehicle_io.odometry import CanSpeedDecoder, NmeaSpeedDecoder
from rfidnav.services.velocity_injection.core import RsuVelocityCore, VehicleVelocityCore
from rfidnav.sim.reader_emulator import serve

EPC = "300833b2ddd9014000000001"
DBC = textwrap.dedent(
    """\
    VERSION ""
    BU_: ECU
    BO_ 1049 WheelSpeed: 8 ECU
     SG_ VehicleSpeed : 0|16@1+ (0.01,0) [0|655.35] "km/h" Vector__XXX
     SG_ Counter : 16|8@1+ (1,0) [0|255] "" Vector__XXX
    """
)


# -- the chip ----------------------------------------------------------------------------------
def test_em4325_framing_byte_by_byte():
    chip = Em4325Model(latency=2)
    rx = chip.transfer(bytes([Command.WRITE_WORD, 0x2C, 0x12, 0x34]) + b"\x00" * 4)
    assert rx[:6] == b"\x00" * 6 and rx[6] & 0x80 and rx[6] & 0x03 == 0  # status after 2 quiet bytes
    rx = chip.transfer(bytes([Command.READ_WORD, 0x2C]) + b"\x00" * 6)
    assert rx[4] & 0x80 and rx[5:7] == b"\x12\x34"
    assert chip.transfer(bytes([0x55, 0x2C]) + b"\x00" * 8) == b"\x00" * 10  # unknown command: silence


def test_em4325_driver_writes_verifies_polls_and_fails_loudly():
    chip = Em4325Model(latency=5, busy_polls=3)
    tag = Em4325(chip)
    words = velocity_block.encode(b"k" * 32, EPC, 7, 12.5, 0.05, 100.0)
    tag.write_user(0, words)
    assert chip.rf_read(0, len(words)) == words
    assert tag.read_word(MemoryMap().user_word0 + 1) == words[1]
    with pytest.raises(Em4325Error, match="outside"):
        tag.write_user(60, [1] * 8)  # past the 64 user words
    with pytest.raises(Em4325Error, match="no answer"):
        Em4325(Em4325Model(latency=200), answer_bytes=16).request_status()  # miswired or too slow
    slow = Em4325(Em4325Model(busy_polls=10_000), write_timeout_s=0.01, poll_interval_s=0.001)
    with pytest.raises(Em4325Error, match="still busy"):
        slow.write_word(0x2C, 1)


def test_em4325_secure_locks_rf_writes_but_not_spi():
    chip = Em4325Model()
    tag = Em4325(chip)
    assert chip.rf_write(0, [0xBAD]) and not chip.locked  # factory state: anyone may write over the air
    tag.secure(0x1234ABCD)
    assert chip.locked and chip.access_password == 0x1234ABCD
    assert not chip.rf_write(0, [0xBAD]) and not chip.rf_write(0, [0xBAD], password=0x11111111)
    assert chip.rf_write(0, [0x600D], password=0x1234ABCD)
    tag.write_user(0, [0x5601])  # the vehicle's own SPI writes go on
    assert chip.rf_read(0, 1) == [0x5601]
    with pytest.raises(ValueError):
        tag.secure(0)


# -- speed -------------------------------------------------------------------------------------
def _can_decoder(**kw) -> CanSpeedDecoder:
    return CanSpeedDecoder(
        database=cantools.database.load_string(DBC, "dbc"), message="WheelSpeed", signal="VehicleSpeed",
        vehicle_id="veh1", **kw,
    )  # fmt: skip


def test_can_speed_from_a_virtual_bus_with_the_dbc():
    db = cantools.database.load_string(DBC, "dbc")
    frame = db.get_message_by_name("WheelSpeed")
    decoder = _can_decoder()
    got = []
    with (
        can.Bus(interface="virtual", channel="rfidnav-test") as tx,
        can.Bus(interface="virtual", channel="rfidnav-test") as rx,
    ):
        for i, kmh in enumerate((0.0, 36.0, 72.0, 108.0)):
            tx.send(
                can.Message(
                    arbitration_id=frame.frame_id,
                    data=frame.encode({"VehicleSpeed": kmh, "Counter": i}),
                    is_extended_id=False,
                )
            )
        tx.send(can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False))  # another ECU's frame
        tx.send(can.Message(arbitration_id=frame.frame_id, data=b"\x01", is_extended_id=False))  # truncated
        for n in range(6):
            message = rx.recv(timeout=1)
            got.append(decoder.decode(message.arbitration_id, bytes(message.data), 1000.0 + n))
    speeds = [o.speed_mps for o in got if o is not None]
    assert speeds == pytest.approx([0.0, 10.0, 20.0, 30.0])  # km/h from the DBC unit
    assert decoder.rejected == {"other_frame": 1, "undecodable": 1}
    assert decoder.decode(frame.frame_id, frame.encode({"VehicleSpeed": 50.0, "Counter": 0}), 999.0) is None
    assert decoder.rejected["out_of_order"] == 1
    with pytest.raises(ValueError, match="unit"):
        CanSpeedDecoder(database=cantools.database.load_string(DBC.replace('"km/h"', '"furlongs"'), "dbc"),
                        message="WheelSpeed", signal="VehicleSpeed", vehicle_id="v")  # fmt: skip


def test_nmea_speed_from_rmc_and_vtg_with_every_bad_sentence_counted():
    decoder = NmeaSpeedDecoder(vehicle_id="veh1")
    rmc = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"
    odo = decoder.decode(rmc, 0.0)
    assert odo is not None and odo.speed_mps == pytest.approx(22.4 * 0.514444)
    assert odo.time_s == pytest.approx(764426119.0)  # 1994-03-23 12:35:19 UTC, the sentence's own time
    vtg = "$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48"
    assert decoder.decode(vtg, 764426120.0).speed_mps == pytest.approx(10.2 / 3.6)
    for bad in (
        "$GPRMC,123519,V,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*7D",  # no fix
        "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*00",  # checksum
        "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47",  # no speed in GGA
        "garbage",
    ):
        assert decoder.decode(bad, 764426121.0) is None
    assert decoder.rejected == {"no_fix": 1, "checksum": 1, "other_sentence": 1, "not_nmea": 1}


# -- the tag writer's core -------------------------------------------------------------------------
def _write(t: float, epc: str = EPC, offset: int = 0, words=(1, 2, 3)) -> TagMemoryWrite:
    return TagMemoryWrite(vehicle_id="veh1", epc=epc, time_s=t, word_offset=offset, words=list(words))


def test_tag_writer_keeps_only_the_newest_record_and_refuses_foreign_writes():
    core = TagWriterCore(vehicle_epcs={"veh1": EPC})
    for t in (1.0, 1.1, 1.2):
        core.handle("tag_memory_write", {}, _write(t))
    assert core.superseded == 2 and core.take().time_s == 1.2 and core.take() is None
    core.handle("tag_memory_write", {}, _write(2.0, epc="300833b2ddd90140000000ff"))
    core.handle("tag_memory_write", {}, _write(2.1, offset=60, words=[0] * 8))
    core.handle("tag_memory_write", {}, _write(1.0))
    assert core.rejected == {"not_our_tag": 1, "outside_user_memory": 1, "out_of_order": 1}
    core.completed(_write(3.0), 0.004)
    core.completed(_write(3.1), 0.02, "Em4325Error: no answer")
    d = core.diagnostics()
    assert d["tag_writes"] == 1 and d["tag_write_failures"] == 1 and d["tag_write_ms_median"] == 4.0


# -- the whole chain -------------------------------------------------------------------------------
class ChipTagSource:
    """The emulated RSU reader's air interface: the vehicle's tag, its user memory read from the
    EM4325 model the vehicle writes over SPI (over the air, as a reader would: ``rf_read``)."""

    def __init__(self, chip: Em4325Model, rate_hz: float = 50.0):
        self.chip, self.rate_hz, self.last_us = chip, rate_hz, None

    def take(self, now_us: int) -> list:
        if self.last_us is None or now_us - self.last_us < 1e6 / self.rate_hz:
            self.last_us = self.last_us or now_us
            return []
        self.last_us = now_us
        memory = self.chip.rf_read(0, velocity_block.WORDS)
        return [llrp.TagReport(1, EPC, now_us, 5, 1234, -5500, 0, memory)]


def test_speed_from_can_reaches_the_rsu_through_the_tag(unused_port):
    keys = simulator_keys(["veh1"])
    vehicle = VehicleVelocityCore(vehicle_epcs={"veh1": EPC}, keys=keys, v2x=False)
    rsu = RsuVelocityCore(fleet={EPC: "veh1"}, keys=keys)
    chip = Em4325Model(busy_polls=2)
    tag = Em4325(chip)
    tag.secure(0x0BADCAFE)
    writer = TagWriterCore(vehicle_epcs={"veh1": EPC})
    decoder = _can_decoder()
    frame = cantools.database.load_string(DBC, "dbc").get_message_by_name("WheelSpeed")

    async def scenario():
        server = await serve("127.0.0.1", unused_port, ChipTagSource(chip))
        reads: list = []
        stop = asyncio.Event()
        client = LLRPClient(ClientConfig("127.0.0.1", unused_port, user_memory_words=8), lambda r, t: reads.extend(r))
        task = asyncio.create_task(client.run(stop))
        with (
            can.Bus(interface="virtual", channel="rfidnav-e2e") as ecu,
            can.Bus(interface="virtual", channel="rfidnav-e2e") as host,
        ):
            for step in range(15):  # the vehicle accelerating 18 -> 60 km/h, a frame every 100 ms
                ecu.send(
                    can.Message(
                        arbitration_id=frame.frame_id,
                        data=frame.encode({"VehicleSpeed": 18.0 + 3 * step, "Counter": step}),
                        is_extended_id=False,
                    )
                )
                message = host.recv(timeout=1)
                odometry = decoder.decode(message.arbitration_id, bytes(message.data), time.time())
                for output in vehicle.handle("odometry", {}, odometry):
                    writer.handle(output.topic, {}, output.message)
                write = writer.take()
                if write is not None:
                    tag.write_user(write.word_offset, list(write.words))
                    writer.completed(write, 0.001)
                await asyncio.sleep(0.1)
        stop.set()
        await asyncio.wait_for(task, 5)
        server.kill()
        return reads

    reads = asyncio.run(scenario())
    gateway = ReaderGatewayCore(
        readers={"rsu1-reader": ReaderBinding("rsu1-reader", "rsu", "rsu1", FCC_HOP_TABLE_HZ, frozenset({1}))}
    )
    decoded = []
    for output in gateway.convert("rsu1-reader", reads, time.time()):
        decoded += [o.message for o in rsu.handle(output.topic, {}, output.message)]
    assert writer.written >= 10 and rsu.rejected.get("velocity_forged", 0) == 0
    speeds = sorted({round(v.speed_mps, 2) for v in decoded})
    assert len(speeds) >= 5 and speeds[0] >= 5.0 - 0.01 and speeds[-1] <= 16.67 + 0.01  # 18..60 km/h
    assert not chip.rf_write(0, [0] * 8)  # and no other reader can overwrite the record


def test_vehicle_io_service_publishes_can_speed_and_writes_the_tag(tmp_path):
    """The service itself, as a process: a replayed NMEA file as its speed source and the chip
    model as its tag; its health says what it published and wrote."""
    nmea = tmp_path / "drive.nmea"
    nmea.write_text(
        "\n".join(
            f"$GPRMC,1235{10 + i:02d},A,4807.038,N,01131.000,E,0{10 + i}.0,084.4,230394,003.1,W" for i in range(20)
        )
    )
    lines = []
    for line in nmea.read_text().splitlines():  # the checksum each sentence needs
        body = line[1:]
        checksum = 0
        for ch in body:
            checksum ^= ord(ch)
        lines.append(f"{line}*{checksum:02X}")
    nmea.write_text("\n".join(lines) + "\n")
    profile = tmp_path / "vehicle.toml"
    site = Path(__file__).resolve().parents[1] / "deploy" / "sites" / "demo.toml"
    profile.write_text(
        textwrap.dedent(
            f"""\
            profile = "vehicle"
            site = "{site}"
            vehicle_id = "veh1"
            services = ["vehicle_io"]
            fleet = [{{ vehicle_id = "veh1", epc = "{EPC}" }}]
            [options.vehicle_io]
            odometry = "gnss"
            gnss = {{ nmea_file = "{nmea}", replay_period_s = 0.05 }}
            tag_writer = "model"
            """
        )
    )
    from rfidnav.services.shell.bus import ZenohSettings, open_session
    from tests.conftest import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    received: list = []
    with open_session(ZenohSettings(mode="router", listen=[endpoint])) as session:
        session.declare_subscriber("rfidnav/v1/**", lambda s: received.append((str(s.key_expr), s.payload.to_bytes())))
        service = subprocess.Popen(
            [sys.executable, "-m", "rfidnav", "run", "vehicle_io", "--profile", str(profile), "--mode", "client",
             "--connect", endpoint],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and sum("odometry" in k for k, _ in received) < 20:
                time.sleep(0.1)
            key = "rfidnav/v1/demo/vehicle/veh1/tag_memory_write"
            session.put(
                key,
                TagMemoryWrite(vehicle_id="veh1", epc=EPC, time_s=1.0, word_offset=0, words=[1, 2]).model_dump_json(),
            )
            time.sleep(1.5)
        finally:
            service.terminate()
            output, _ = service.communicate(timeout=15)
    odometry = [VehicleOdometry.model_validate_json(p) for k, p in received if k.endswith("/odometry")]
    assert len(odometry) == 20 and odometry[0].speed_mps == pytest.approx(10 * 0.514444), output[-2000:]
    import json

    health = [json.loads(p) for k, p in received if "/health/vehicle_io/" in k]
    assert health and health[-1]["detail"]["tag_writes"] == 1 and health[-1]["detail"]["speeds_decoded"] == 20, (
        health[-1] if health else output[-2000:]
    )


def test_a_vehicle_host_on_a_virtual_can_bus_reads_road_tags_with_an_emulated_bumper_reader(site, unused_port):
    """The vehicle host end to end: speed from a virtual CAN bus -> lane positioning (the bayes
    scheduler) -> read commands -> the gateway's plans on an emulated LLRP bumper reader, which
    reads the road tags the vehicle really passes -> attempts and reads back into lane
    positioning, which then knows where the vehicle is within its bound."""
    from rfidnav.schemas.site import road_tag_map
    from rfidnav.services.common.core import Output
    from rfidnav.services.lane_positioning.core import LanePositioningCore

    rear, front, width = site.bumper_reader.read_area
    lane_tags = [t for t in road_tag_map(site) if t.lane == 0]
    direction = site.road(lane_tags[0].road_id).lane(0).direction
    speed_kmh = 72.0
    speed, t0 = speed_kmh / 3.6, time.time()
    s0 = lane_tags[10].s_m - 3.0 * direction  # 3 m before a tag
    passed = [t for t in lane_tags if 0 < (t.s_m - s0) * direction < speed * 3.0]

    def s_at(t: float) -> float:  # the vehicle's true station (a 1 % fast speedometer below)
        return s0 + speed * (t - t0) * direction

    def air(start_us: int, stop_us: int) -> list:
        s = s_at(start_us / 1e6)
        for tag in passed:
            x = (tag.s_m - s) * direction
            if rear + speed * (stop_us - start_us) / 1e6 <= x <= front:
                return [llrp.TagReport(1, tag.epc, start_us, 5, 1000, -4800, None, None)]
        return []

    lane = LanePositioningCore(site=site, vehicles={"veh1"})
    gateway = ReaderGatewayCore(
        readers={"veh1-bumper": ReaderBinding("veh1-bumper", "vehicle", "veh1", FCC_HOP_TABLE_HZ, frozenset({1}))},
        attempt_duration_s=site.bumper_reader.attempt_time_s,
    )
    frame = cantools.database.load_string(DBC, "dbc").get_message_by_name("WheelSpeed")
    decoder = _can_decoder()
    positions: list = []

    async def scenario():
        from rfidnav.sim.emulated_reader import EmulatedReader
        from rfidnav.sim.reader_emulator import QueueTagSource

        server = await serve("127.0.0.1", unused_port, QueueTagSource(), reader_factory=lambda: EmulatedReader(air=air))
        stop = asyncio.Event()

        def to_lane(outputs) -> None:
            for output in outputs:
                for out in lane.handle(output.topic, dict(output.fields), output.message):
                    if out.topic == "lane_position":
                        positions.append(out.message)
                    elif out.topic == "read_command":
                        planned = gateway.plan_for(out.message, "veh1")
                        if planned is not None:
                            client.set_plan(planned[1])

        client = LLRPClient(
            ClientConfig("127.0.0.1", unused_port, antennas=(1,), report_every_n=1, timed_attempts=True),
            lambda reports, host_time: to_lane(gateway.convert("veh1-bumper", reports, host_time)),
            on_attempt=lambda start, end, epcs, plan: to_lane(gateway.attempt("veh1-bumper", start, end, epcs, plan)),
        )
        task = asyncio.create_task(client.run(stop))
        deadline = time.monotonic() + 5
        while not client.stats.connected and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        with (
            can.Bus(interface="virtual", channel="rfidnav-bumper") as ecu,
            can.Bus(interface="virtual", channel="rfidnav-bumper") as host,
        ):
            while time.time() - t0 < 3.0:
                signal = {"VehicleSpeed": speed_kmh * 1.01, "Counter": int((time.time() - t0) * 10) % 256}
                ecu.send(can.Message(arbitration_id=frame.frame_id, data=frame.encode(signal), is_extended_id=False))
                message = host.recv(timeout=1)
                odometry = decoder.decode(message.arbitration_id, bytes(message.data), time.time())
                to_lane([Output("odometry", {"vehicle": "veh1"}, odometry)])
                await asyncio.sleep(0.02)
        stop.set()
        await asyncio.wait_for(task, 5)
        server.kill()
        return client

    client = asyncio.run(scenario())
    read = {p.last_tag_epc for p in positions if p.source == "road_tag"}
    assert len(passed) >= 8 and len(read & {t.epc for t in passed}) >= len(passed) - 2, (len(read), len(passed))
    assert client.stats.attempts >= len(read) and client.stats.plans_applied >= 5
    settled = [p for p in positions if p.last_tag_epc is not None]
    assert settled and all(abs(p.s_m - s_at(p.time_s)) <= p.error_bound_m for p in settled)
    assert lane.diagnostics()["attempts_reported"] == client.stats.attempts
