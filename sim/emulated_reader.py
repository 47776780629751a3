"""The emulated reader's state machine: decoded client messages and tag reads in, frames out.

Pure (no sockets, no clock: every call is given the reader's time in microseconds), so a test
drives it message by message. It follows LLRP 1.0.1 for what a client may ask of a C1G2 reader:

- capabilities (general device, LLRP, regulatory with the hop and power tables and the RF mode
  table, C1G2 air protocol), per RequestedData;
- GET_READER_CONFIG / SET_READER_CONFIG with the standard sections: identification, antenna
  properties and configuration, RO and access report specs, event notification states,
  keepalive, GPI and GPO state, events-and-reports, the configuration state value;
- ROSpecs: Disabled / Inactive / Active, priority preemption, start triggers Null, Immediate,
  Periodic (with or without a UTCTimestamp, started on time however late the loop notices) and
  GPI, stop triggers Null, Duration and GPI-with-timeout, one AISpec with stop
  triggers Null, Duration, GPI-with-timeout and tag observation; reports upon N tags or at the
  end of the AISpec / ROSpec, or held for GET_REPORT; ROSpec and AISpec events when enabled;
- AccessSpecs with a C1G2Read (target-tag matching on the EPC bank, operation-count stop);
- the right LLRPStatus code for every refusal, each refusal logged and counted by reason;
- an optional air model for readers whose reads depend on when they run (a bumper reader's timed
  attempts): asked, as each Duration-bounded ROSpec starts, what that run will singulate.

The TCP shell (one client at a time, idle timeout, frame caps, keepalives) is
``rfidnav.sim.reader_emulator``.
"""

from __future__ import annotations

import binascii
import logging
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from rfidnav.schemas.rf_bands import FCC_HOP_TABLE_HZ
from rfidnav.services.reader_gateway import llrp
from rfidnav.services.reader_gateway.llrp import IMPINJ, Impinj, Message, Msg, P, Param
from rfidnav.services.reader_gateway.llrp.messages import ReaderIdentity, Status
from rfidnav.services.reader_gateway.llrp.reports import GATEWAY_CONTENT

log = logging.getLogger("rfidnav.emulator")

DISABLED, INACTIVE, ACTIVE = 0, 1, 2
MAX_HELD_REPORTS = 10_000  # TagReportData held for GET_REPORT (report trigger None) before the oldest go


class Refused(Exception):
    """A request the reader refuses: its LLRPStatus code and the reason a client is told."""

    def __init__(self, code: int, text: str):
        super().__init__(text)
        self.code = code
        self.text = text


class Event:
    """EventNotificationState event types."""

    HOPPING = 0
    GPI = 1
    ROSPEC = 2
    REPORT_BUFFER_FILL = 3
    READER_EXCEPTION = 4
    RF_SURVEY = 5
    AISPEC = 6
    AISPEC_WITH_SINGULATION = 7
    ANTENNA = 8


class ConfigData:
    """GET_READER_CONFIG RequestedData values."""

    ALL = 0
    IDENTIFICATION = 1
    ANTENNA_PROPERTIES = 2
    ANTENNA_CONFIGURATION = 3
    RO_REPORT_SPEC = 4
    EVENT_NOTIFICATION_SPEC = 5
    ACCESS_REPORT_SPEC = 6
    CONFIGURATION_STATE = 7
    KEEPALIVE_SPEC = 8
    GPI_STATE = 9
    GPO_DATA = 10
    EVENTS_AND_REPORTS = 11


@dataclass
class ReportSpec:
    trigger: int = 2  # 0 none (hold for GET_REPORT), 1 N or end of AISpec, 2 N or end of ROSpec
    every_n: int = 1  # 0: no N limit (only the end of the spec reports)
    content: int = GATEWAY_CONTENT
    pc_and_crc: bool = False
    phase: bool = False
    peak_rssi: bool = False
    doppler: bool = False
    param: Param | None = None  # as the client sent it, for GET_READER_CONFIG


@dataclass
class GpiTrigger:
    port: int
    event: bool
    timeout_ms: int


@dataclass
class Observation:
    kind: int  # 0 N observations, 1 no new tag for T ms, 2 N attempts, 3 N unique tags, 4 no new unique tag for T
    tags: int
    attempts: int
    quiet_ms: int
    timeout_ms: int


@dataclass
class RoSpec:
    spec_id: int
    priority: int
    param: Param
    start_kind: int = 0  # 0 Null, 1 Immediate, 2 Periodic, 3 GPI
    offset_ms: int = 0
    period_ms: int = 0
    first_start_utc_us: int | None = None  # a periodic trigger's UTCTimestamp, if it has one
    start_gpi: GpiTrigger | None = None
    stop_kind: int = 0  # 0 Null, 1 Duration, 2 GPI with timeout
    stop_duration_ms: int = 0
    stop_gpi: GpiTrigger | None = None
    antennas: frozenset[int] = frozenset()  # empty: all
    ai_stop_kind: int = 0  # 0 Null, 1 Duration, 2 GPI with timeout, 3 tag observation
    ai_duration_ms: int = 0
    ai_gpi: GpiTrigger | None = None
    observation: Observation | None = None
    report: ReportSpec | None = None  # None: the reader's configured ROReportSpec
    state: int = DISABLED
    # while active
    started_us: int = 0
    ai_started_us: int = 0
    next_start_us: int | None = None
    seen: set[str] = field(default_factory=set)
    air_reads: list = field(default_factory=list)  # what the air model says this timed run singulates
    observations: int = 0
    attempts: int = 0
    last_new_us: int = 0


@dataclass
class AccessSpec:
    spec_id: int
    antenna: int  # 0: all
    rospec_id: int  # 0: all
    targets: tuple[tuple[int, bool, int, tuple[int, bytes], tuple[int, bytes]], ...]  # bank, match, pointer, mask, data
    op_spec_id: int
    bank: int
    word_pointer: int
    word_count: int
    stop_after: int  # 0: never
    param: Param
    enabled: bool = False
    executed: int = 0


def _epc_bank(epc: str) -> tuple[int, int, int, int]:
    """The EPC bank (CRC-16, PC, EPC) as one integer, its length in bits, its PC and CRC words."""
    data = bytes.fromhex(epc)
    pc = (len(data) // 2) << 11  # the PC's length field: EPC words
    crc = binascii.crc_hqx(pc.to_bytes(2, "big") + data, 0xFFFF) ^ 0xFFFF  # the Gen2 CRC-16
    bank = crc.to_bytes(2, "big") + pc.to_bytes(2, "big") + data
    return int.from_bytes(bank, "big"), len(bank) * 8, pc, crc


def _target_matches(target, epc: str) -> bool:
    bank, match, pointer, (mask_bits, mask), (data_bits, data) = target
    if mask_bits == 0:
        return True
    if bank != 1:  # only the EPC bank is modelled; a filter on another bank matches nothing
        return not match
    value, length, _, _ = _epc_bank(epc)
    if pointer + mask_bits > length:
        return not match
    window = (value >> (length - pointer - mask_bits)) & ((1 << mask_bits) - 1)
    mask_value = int.from_bytes(mask, "big") >> (len(mask) * 8 - mask_bits)
    data_value = int.from_bytes(data, "big") >> (len(data) * 8 - data_bits) if data_bits else 0
    equal = (window & mask_value) == (data_value & mask_value)
    return equal == match


AirModel = Callable[[int, int], list]


@dataclass
class EmulatedReader:
    hop_table_hz: tuple[float, ...] = FCC_HOP_TABLE_HZ
    refuse_delete_all: bool = False  # a quirk some readers have: DELETE_ROSPEC 0 is refused
    refuse_rf_transmitter: bool = False  # another: an RFTransmitter in the ROSpec is refused
    power_table_dbm: tuple[float, ...] = tuple(10.0 + 0.25 * i for i in range(91))  # 10 .. 32.5 dBm
    identity: ReaderIdentity = field(default_factory=ReaderIdentity)
    reader_id: bytes = bytes.fromhex("0016250000000001")  # an EUI-64 style MAC identification
    transmit_power_dbm: dict[int, float] = field(default_factory=dict)  # antenna -> set power
    extensions: bool = False
    rospecs: dict[int, RoSpec] = field(default_factory=dict)
    access: dict[int, AccessSpec] = field(default_factory=dict)
    keepalive_ms: int = 0
    events: dict[int, bool] = field(default_factory=dict)
    gpi_state: dict[int, bool] = field(default_factory=dict)
    gpi_enabled: dict[int, bool] = field(default_factory=dict)
    gpo_state: dict[int, bool] = field(default_factory=dict)
    report_spec: ReportSpec = field(default_factory=ReportSpec)
    access_report_trigger: int = 1  # 1: access results go with the RO report
    hold_events_on_reconnect: bool = False
    antenna_config: dict[int, Param] = field(default_factory=dict)  # antenna -> AntennaConfiguration as set
    refusals: Counter = field(default_factory=Counter)
    held_dropped: int = 0
    reads_offered: int = 0  # tag reads the air interface produced while connected
    reads_reported: int = 0  # of those, reads an active ROSpec took into its reports
    # For readers whose reads depend on when they inventory (a bumper reader's attempts: a tag
    # is read only if it stays in the read area for the whole run): (start, stop) reader time in
    # microseconds -> the tag reads of a Duration-bounded ROSpec that runs then.
    air: AirModel | None = None
    reports_enabled: bool = False  # the client sent ENABLE_EVENTS_AND_REPORTS: it is listening
    timed_runs: int = 0  # Duration-bounded ROSpec runs (a bumper reader's attempts)
    timed_runs_cut: int = 0  # of those, runs stopped early that would have read a tag
    _config_state: int = 1
    _held: deque = field(default_factory=lambda: deque(maxlen=MAX_HELD_REPORTS))
    _pending: list[bytes] = field(default_factory=list)
    _next_id: int = 1000

    def __post_init__(self) -> None:
        self._factory_defaults()

    def _factory_defaults(self) -> None:
        self.rospecs.clear()
        self.access.clear()
        self.keepalive_ms = 0
        self.events = {kind: False for kind in range(9)}
        self.gpi_enabled = {port: True for port in range(1, self.identity.gpis + 1)}
        for port in range(1, self.identity.gpis + 1):
            self.gpi_state.setdefault(port, False)
        self.gpo_state = {port: False for port in range(1, self.identity.gpos + 1)}
        self.report_spec = ReportSpec()
        self.access_report_trigger = 1
        self.antenna_config.clear()
        self.transmit_power_dbm.clear()
        self._held.clear()
        self._pending.clear()
        self._config_state += 1

    # -- what the shell asks -------------------------------------------------------------------
    @property
    def running(self) -> int | None:
        """The active ROSpec's id, or None."""
        return next((s.spec_id for s in self.rospecs.values() if s.state == ACTIVE), None)

    def _msg_id(self) -> int:
        self._next_id += 1
        return self._next_id

    def connected(self, utc_us: int) -> bytes:
        return llrp.encode_message(llrp.connection_event(self._msg_id(), utc_us))

    def keepalive(self) -> bytes:
        return llrp.encode_message(Message(Msg.KEEPALIVE, self._msg_id()))

    def next_timer_us(self) -> int | None:
        """When the next periodic start or Duration stop is due (the shell wakes for it)."""
        due = [s.next_start_us for s in self.rospecs.values() if s.state == INACTIVE and s.next_start_us is not None]
        due += [
            s.started_us + s.stop_duration_ms * 1000
            for s in self.rospecs.values()
            if s.state == ACTIVE and s.stop_kind == 1
        ]
        return min(due, default=None)

    def handle(self, m: Message, now_us: int) -> list[bytes]:
        """One client message -> the frames a reader answers with (its response, then any reports
        or events the request caused, such as a ROSpec starting or ending). Timers that fell due
        before the message run first: the reader's clock does not wait for its loop."""
        self._run_timers(now_us)
        try:
            answer = self._answer(m, now_us)
        except Refused as refusal:
            self.refusals[f"{m.type}:{refusal.code}"] += 1
            log.warning("emulator: refused message type %d (id %d): %s (status %d)", m.type, m.id, refusal.text,
                        refusal.code)  # fmt: skip
            answer = llrp.response(m, refusal.code, refusal.text)
        out = [llrp.encode_message(answer)] if answer is not None else []
        out += self._pending
        self._pending = []
        return out

    def refuse_frame(self, msg_id: int, reason: str) -> bytes:
        """An ERROR_MESSAGE for bytes that framed correctly but did not decode."""
        self.refusals["undecodable"] += 1
        log.warning("emulator: refused an undecodable message (id %d): %s", msg_id, reason)
        return llrp.encode_message(
            Message(Msg.ERROR_MESSAGE, msg_id, (), (llrp.status(Status.PARAMETER_ERROR, reason[:200]),))
        )

    def advance(self, now_us: int, reads: list) -> list[bytes]:
        """Time passes to ``now_us`` and the antennas singulated ``reads`` (tag reads with the
        tag's whole user memory): triggers fire, reads go into reports, due reports go out."""
        self._run_timers(now_us)
        spec = self._active()
        self.reads_offered += len(reads)
        if spec is not None:
            spec.attempts += 1
            for r in reads:
                if r.first_seen_us < spec.ai_started_us or (spec.antennas and r.antenna_id not in spec.antennas):
                    continue
                self._observe(spec, r, now_us)
                if self._observation_done(spec):
                    self._aispec_done(spec, r.first_seen_us)
                    if spec.state != ACTIVE:
                        break
            if spec.state == ACTIVE:
                self._check_stops(spec, now_us)
        out, self._pending = self._pending, []
        return out

    def set_gpi(self, port: int, state: bool, now_us: int) -> list[bytes]:
        """A GPI input changes: GPI start and stop triggers fire, a GPI event goes out if enabled."""
        if self.gpi_state.get(port) == state or not self.gpi_enabled.get(port, False):
            self.gpi_state[port] = state
            return []
        self.gpi_state[port] = state
        if self.events[Event.GPI]:
            self._event(now_us, Param(P.GPI_EVENT, (port, 0x80 if state else 0)))
        for spec in self.rospecs.values():
            if spec.state == ACTIVE:
                for trigger in (spec.stop_gpi, spec.ai_gpi):
                    if trigger is not None and trigger.port == port and trigger.event == state:
                        self._end(spec, now_us)
                        break
            elif spec.state == INACTIVE and spec.start_gpi is not None:
                if spec.start_gpi.port == port and spec.start_gpi.event == state:
                    self._start(spec, now_us)
        out, self._pending = self._pending, []
        return out

    # -- requests ------------------------------------------------------------------------------
    def _answer(self, m: Message, now_us: int) -> Message | None:
        kind = m.type
        if kind == Msg.KEEPALIVE_ACK:
            return None
        if kind == Msg.CUSTOM_MESSAGE:
            if m.vendor == IMPINJ and m.subtype == Impinj.ENABLE_EXTENSIONS:
                self.extensions = True
                return llrp.response(m)
            raise Refused(Status.UNSUPPORTED_MESSAGE, f"custom message {m.vendor}/{m.subtype} unsupported")
        if kind == Msg.GET_READER_CAPABILITIES:
            return llrp.capabilities_response(m, self.hop_table_hz, self.power_table_dbm, self.identity)
        if kind == Msg.GET_READER_CONFIG:
            return self._get_config(m)
        if kind == Msg.SET_READER_CONFIG:
            self._set_config(m)
            return llrp.response(m)
        if kind == Msg.ADD_ROSPEC:
            self._add_rospec(m)
            return llrp.response(m)
        if kind in (Msg.ENABLE_ROSPEC, Msg.START_ROSPEC, Msg.STOP_ROSPEC, Msg.DISABLE_ROSPEC, Msg.DELETE_ROSPEC):
            self._rospec_command(m, now_us)
            return llrp.response(m)
        if kind == Msg.GET_ROSPECS:
            specs = tuple(self._with_state(s.param, s.state) for s in self.rospecs.values())
            return Message(Msg.GET_ROSPECS_RESPONSE, m.id, (), (llrp.status(), *specs))
        if kind == Msg.ADD_ACCESSSPEC:
            self._add_accessspec(m)
            return llrp.response(m)
        if kind in (Msg.ENABLE_ACCESSSPEC, Msg.DISABLE_ACCESSSPEC, Msg.DELETE_ACCESSSPEC):
            self._accessspec_command(m)
            return llrp.response(m)
        if kind == Msg.GET_ACCESSSPECS:
            specs = tuple(self._with_state(a.param, int(a.enabled)) for a in self.access.values())
            return Message(Msg.GET_ACCESSSPECS_RESPONSE, m.id, (), (llrp.status(), *specs))
        if kind == Msg.GET_REPORT:
            self._flush_held()
            return None  # the answer is the RO_ACCESS_REPORT itself
        if kind == Msg.ENABLE_EVENTS_AND_REPORTS:
            self.reports_enabled = True
            return None  # no response is defined for it
        if kind == Msg.CLOSE_CONNECTION:
            for spec in self.rospecs.values():
                if spec.state == ACTIVE:
                    spec.state = INACTIVE
            return llrp.response(m)
        raise Refused(Status.UNSUPPORTED_MESSAGE, f"message type {kind} unsupported")

    @staticmethod
    def _with_state(param: Param, state: int) -> Param:
        if param.type == P.ROSPEC:
            return Param(param.type, (param.fields[0], param.fields[1], state), param.children)
        return Param(param.type, param.fields[:3] + (state,) + param.fields[4:], param.children)

    # -- configuration -------------------------------------------------------------------------
    def _get_config(self, m: Message) -> Message:
        antenna, requested, gpi_port, gpo_port = m.fields
        if requested > ConfigData.EVENTS_AND_REPORTS:
            raise Refused(Status.FIELD_ERROR, f"RequestedData {requested} is not defined")
        if antenna > self.identity.antennas:
            raise Refused(Status.FIELD_ERROR, f"no antenna {antenna}")
        antennas = range(1, self.identity.antennas + 1) if antenna == 0 else (antenna,)
        want = lambda section: requested in (ConfigData.ALL, section)  # noqa: E731
        out: list[Param] = [llrp.status()]
        if want(ConfigData.IDENTIFICATION):
            out.append(Param(P.IDENTIFICATION, (0, self.reader_id)))
        if want(ConfigData.ANTENNA_PROPERTIES):
            out += [Param(P.ANTENNA_PROPERTIES, (0x80, a, 600)) for a in antennas]  # connected, 6 dBi
        if want(ConfigData.ANTENNA_CONFIGURATION):
            out += [self._antenna_configuration(a) for a in antennas]
        if want(ConfigData.EVENT_NOTIFICATION_SPEC):
            states = tuple(Param(P.EVENT_NOTIFICATION_STATE, (k, 0x80 if on else 0)) for k, on in self.events.items())
            out.append(Param(P.READER_EVENT_NOTIFICATION_SPEC, (), states))
        if want(ConfigData.RO_REPORT_SPEC):
            out.append(self._ro_report_param())
        if want(ConfigData.ACCESS_REPORT_SPEC):
            out.append(Param(P.ACCESS_REPORT_SPEC, (self.access_report_trigger,)))
        if want(ConfigData.CONFIGURATION_STATE):
            out.append(Param(P.LLRP_CONFIGURATION_STATE_VALUE, (self._config_state,)))
        if want(ConfigData.KEEPALIVE_SPEC):
            out.append(Param(P.KEEPALIVE_SPEC, (1 if self.keepalive_ms else 0, self.keepalive_ms)))
        if want(ConfigData.GPI_STATE):
            ports = self.gpi_state if gpi_port == 0 else {gpi_port: self.gpi_state.get(gpi_port, False)}
            out += [
                Param(P.GPI_PORT_CURRENT_STATE, (p, 0x80 if self.gpi_enabled.get(p) else 0, 1 if on else 0))
                for p, on in ports.items()
            ]
        if want(ConfigData.GPO_DATA):
            ports = self.gpo_state if gpo_port == 0 else {gpo_port: self.gpo_state.get(gpo_port, False)}
            out += [Param(P.GPO_WRITE_DATA, (p, 0x80 if on else 0)) for p, on in ports.items()]
        if want(ConfigData.EVENTS_AND_REPORTS):
            out.append(Param(P.EVENTS_AND_REPORTS, (0x80 if self.hold_events_on_reconnect else 0,)))
        return Message(Msg.GET_READER_CONFIG_RESPONSE, m.id, (), tuple(out))

    def _antenna_configuration(self, antenna: int) -> Param:
        if antenna in self.antenna_config:
            return self.antenna_config[antenna]
        power_index = len(self.power_table_dbm)  # factory default: full power
        if antenna in self.transmit_power_dbm:
            power_index = self.power_table_dbm.index(self.transmit_power_dbm[antenna]) + 1
        return Param(
            P.ANTENNA_CONFIGURATION,
            (antenna,),
            (Param(P.RF_RECEIVER, (1,)), Param(P.RF_TRANSMITTER, (1, 1, power_index))),
        )

    def _ro_report_param(self) -> Param:
        spec = self.report_spec
        if spec.param is not None:
            return spec.param
        selector = Param(P.TAG_REPORT_CONTENT_SELECTOR, (spec.content,), (Param(P.C1G2_EPC_MEMORY_SELECTOR, (0,)),))
        return Param(P.RO_REPORT_SPEC, (spec.trigger, spec.every_n), (selector,))

    def _set_config(self, m: Message) -> None:
        # validate everything before applying anything: a refused SET_READER_CONFIG changes nothing
        allowed = {
            P.READER_EVENT_NOTIFICATION_SPEC, P.ANTENNA_PROPERTIES, P.ANTENNA_CONFIGURATION, P.RO_REPORT_SPEC,
            P.ACCESS_REPORT_SPEC, P.KEEPALIVE_SPEC, P.GPO_WRITE_DATA, P.GPI_PORT_CURRENT_STATE, P.EVENTS_AND_REPORTS,
        }  # fmt: skip
        for p in m.params:
            if p.type == P.CUSTOM:
                continue  # vendor settings (Impinj search mode, antenna events...) are accepted and not modelled
            if p.type not in allowed:
                raise Refused(Status.UNEXPECTED_PARAMETER, f"parameter {p.type} does not belong in SET_READER_CONFIG")
        report = m.find(P.RO_REPORT_SPEC)
        new_report = self._parse_report(report) if isinstance(report, Param) else None
        powers = {}
        for p in m.params:
            if p.type == P.ANTENNA_CONFIGURATION:
                powers.update(self._transmit_powers((p,)))
            if p.type in (P.ANTENNA_PROPERTIES, P.ANTENNA_CONFIGURATION):
                antenna = p.fields[1] if p.type == P.ANTENNA_PROPERTIES else p.fields[0]
                if antenna > self.identity.antennas:
                    raise Refused(Status.FIELD_ERROR, f"no antenna {antenna}")
            if p.type == P.GPO_WRITE_DATA and p.fields[0] not in self.gpo_state:
                raise Refused(Status.FIELD_ERROR, f"no GPO port {p.fields[0]}")
            if p.type == P.GPI_PORT_CURRENT_STATE and p.fields[0] not in self.gpi_state:
                raise Refused(Status.FIELD_ERROR, f"no GPI port {p.fields[0]}")
            if p.type == P.KEEPALIVE_SPEC and p.fields[0] > 1:
                raise Refused(Status.FIELD_ERROR, f"keepalive trigger type {p.fields[0]} is not defined")
        if m.fields and m.fields[0] & 0x80:  # ResetToFactoryDefaults, then the rest of the message
            self._factory_defaults()
        for p in m.params:
            if p.type == P.READER_EVENT_NOTIFICATION_SPEC:
                for state in p.children:
                    if isinstance(state, Param) and state.type == P.EVENT_NOTIFICATION_STATE:
                        self.events[state.fields[0]] = bool(state.fields[1] & 0x80)
            elif p.type == P.ANTENNA_CONFIGURATION:
                self.antenna_config[p.fields[0]] = p
            elif p.type == P.ACCESS_REPORT_SPEC:
                self.access_report_trigger = p.fields[0]
            elif p.type == P.KEEPALIVE_SPEC:
                self.keepalive_ms = p.fields[1] if p.fields[0] == 1 else 0
            elif p.type == P.GPO_WRITE_DATA:
                self.gpo_state[p.fields[0]] = bool(p.fields[1] & 0x80)
            elif p.type == P.GPI_PORT_CURRENT_STATE:
                self.gpi_enabled[p.fields[0]] = bool(p.fields[1] & 0x80)
            elif p.type == P.EVENTS_AND_REPORTS:
                self.hold_events_on_reconnect = bool(p.fields[0] & 0x80)
        if new_report is not None:
            self.report_spec = new_report
        self.transmit_power_dbm.update(powers)
        self._config_state += 1

    def _transmit_powers(self, configs) -> dict[int, float]:
        """antenna -> dBm, from AntennaConfiguration parameters (0: every antenna)."""
        powers = {}
        for config in configs:
            if isinstance(config, Param) and config.type == P.ANTENNA_CONFIGURATION:
                transmitter = config.find(P.RF_TRANSMITTER)
                if not isinstance(transmitter, Param):
                    continue
                if self.refuse_rf_transmitter:
                    raise Refused(Status.UNSUPPORTED_PARAMETER, "RFTransmitter not supported")
                hop_table, _, index = transmitter.fields
                if hop_table != 1:
                    raise Refused(Status.FIELD_ERROR, f"no hop table {hop_table}")
                if not 1 <= index <= len(self.power_table_dbm):
                    raise Refused(Status.FIELD_ERROR, f"TransmitPower index {index} out of the table")
                antennas = range(1, self.identity.antennas + 1) if config.fields[0] == 0 else (config.fields[0],)
                powers.update({a: self.power_table_dbm[index - 1] for a in antennas})
        return powers

    def _parse_report(self, report: Param) -> ReportSpec:
        trigger, every_n = report.fields
        if trigger > 2:
            raise Refused(Status.FIELD_ERROR, f"ROReportTrigger {trigger} is not defined")
        spec = ReportSpec(trigger, every_n, 0, param=report)
        selector = report.find(P.TAG_REPORT_CONTENT_SELECTOR)
        if isinstance(selector, Param):
            spec.content = selector.fields[0]
            memory = selector.find(P.C1G2_EPC_MEMORY_SELECTOR)
            spec.pc_and_crc = isinstance(memory, Param) and bool(memory.fields[0] & 0xC0)
        impinj = report.find(P.CUSTOM, Impinj.TAG_REPORT_CONTENT_SELECTOR)
        if isinstance(impinj, Param):
            for child in impinj.children:
                on = bool(child.fields and child.fields[0])
                if child.subtype == Impinj.ENABLE_RF_PHASE_ANGLE:
                    spec.phase = on
                elif child.subtype == Impinj.ENABLE_PEAK_RSSI:
                    spec.peak_rssi = on
                elif child.subtype == Impinj.ENABLE_RF_DOPPLER:
                    spec.doppler = on
        return spec

    # -- ROSpecs -------------------------------------------------------------------------------
    def _gpi(self, trigger: Param | None, what: str) -> GpiTrigger:
        value = trigger.find(P.GPI_TRIGGER_VALUE) if trigger is not None else None
        if not isinstance(value, Param):
            raise Refused(Status.MISSING_PARAMETER, f"{what}: a GPI trigger needs a GPITriggerValue")
        port, event, timeout = value.fields
        if port not in self.gpi_state:
            raise Refused(Status.FIELD_ERROR, f"{what}: no GPI port {port}")
        return GpiTrigger(port, bool(event & 0x80), timeout)

    def _add_rospec(self, m: Message) -> None:
        spec_param = m.find(P.ROSPEC)
        if not isinstance(spec_param, Param):
            raise Refused(Status.MISSING_PARAMETER, "ADD_ROSPEC without a ROSpec")
        spec_id, priority, state = spec_param.fields
        if spec_id == 0:
            raise Refused(Status.FIELD_ERROR, "ROSpecID 0 is reserved")
        if spec_id in self.rospecs:
            raise Refused(Status.FIELD_ERROR, f"ROSpec {spec_id} exists")
        if priority > 7:
            raise Refused(Status.FIELD_ERROR, f"priority {priority} is above 7")
        if state != DISABLED:
            raise Refused(Status.FIELD_ERROR, "a ROSpec must be added in the Disabled state")
        if len(self.rospecs) >= self.identity.max_rospecs:
            raise Refused(Status.OVERFLOW_PARAMETER, f"the reader holds at most {self.identity.max_rospecs} ROSpecs")
        spec = RoSpec(spec_id, priority, spec_param)
        boundary = spec_param.find(P.RO_BOUNDARY_SPEC)
        if not isinstance(boundary, Param):
            raise Refused(Status.MISSING_PARAMETER, "ROSpec without an ROBoundarySpec")
        start = boundary.find(P.ROSPEC_START_TRIGGER)
        stop = boundary.find(P.ROSPEC_STOP_TRIGGER)
        if not isinstance(start, Param) or not isinstance(stop, Param):
            raise Refused(Status.MISSING_PARAMETER, "ROBoundarySpec needs a start and a stop trigger")
        spec.start_kind = start.fields[0]
        if spec.start_kind > 3:
            raise Refused(Status.FIELD_ERROR, f"ROSpecStartTriggerType {spec.start_kind} is not defined")
        if spec.start_kind == 2:
            periodic = start.find(P.PERIODIC_TRIGGER_VALUE)
            if not isinstance(periodic, Param):
                raise Refused(Status.MISSING_PARAMETER, "a periodic start trigger needs a PeriodicTriggerValue")
            spec.offset_ms, spec.period_ms = periodic.fields
            utc = periodic.find(P.UTC_TIMESTAMP)
            spec.first_start_utc_us = utc.fields[0] if isinstance(utc, Param) else None
        elif spec.start_kind == 3:
            spec.start_gpi = self._gpi(start, "start trigger")
        spec.stop_kind, spec.stop_duration_ms = stop.fields
        if spec.stop_kind > 2:
            raise Refused(Status.FIELD_ERROR, f"ROSpecStopTriggerType {spec.stop_kind} is not defined")
        if spec.stop_kind == 2:
            spec.stop_gpi = self._gpi(stop, "stop trigger")
        unsupported = [p.type for p in spec_param.children if p.type in (P.RF_SURVEY_SPEC, P.LOOP_SPEC)]
        if unsupported:
            raise Refused(Status.UNSUPPORTED_PARAMETER, f"spec type {unsupported[0]} unsupported (AISpec only)")
        aispecs = [p for p in spec_param.children if p.type == P.AISPEC]
        if not aispecs:
            raise Refused(Status.MISSING_PARAMETER, "ROSpec without an AISpec")
        if len(aispecs) > 1:
            raise Refused(Status.OVERFLOW_PARAMETER, "the reader runs one AISpec per ROSpec")
        self._parse_aispec(spec, aispecs[0])
        report = spec_param.find(P.RO_REPORT_SPEC)
        spec.report = self._parse_report(report) if isinstance(report, Param) else None
        self.rospecs[spec_id] = spec

    def _parse_aispec(self, spec: RoSpec, ai: Param) -> None:
        antennas = ai.fields[0]
        if any(a > self.identity.antennas for a in antennas):
            raise Refused(
                Status.FIELD_ERROR, f"AISpec names antennas {antennas}; the reader has {self.identity.antennas}"
            )
        spec.antennas = frozenset() if 0 in antennas else frozenset(antennas)
        stop = ai.find(P.AISPEC_STOP_TRIGGER)
        if not isinstance(stop, Param):
            raise Refused(Status.MISSING_PARAMETER, "AISpec without an AISpecStopTrigger")
        spec.ai_stop_kind, spec.ai_duration_ms = stop.fields
        if spec.ai_stop_kind > 3:
            raise Refused(Status.FIELD_ERROR, f"AISpecStopTriggerType {spec.ai_stop_kind} is not defined")
        if spec.ai_stop_kind == 2:
            spec.ai_gpi = self._gpi(stop, "AISpec stop trigger")
        if spec.ai_stop_kind == 3:
            observation = stop.find(P.TAG_OBSERVATION_TRIGGER)
            if not isinstance(observation, Param):
                raise Refused(Status.MISSING_PARAMETER, "a tag observation stop needs a TagObservationTrigger")
            kind, _, tags, attempts, quiet_ms, timeout_ms = observation.fields
            if kind > 4:
                raise Refused(Status.FIELD_ERROR, f"TagObservationTrigger type {kind} is not defined")
            spec.observation = Observation(kind, tags, attempts, quiet_ms, timeout_ms)
        inventories = [p for p in ai.children if p.type == P.INVENTORY_PARAMETER_SPEC]
        if not inventories:
            raise Refused(Status.MISSING_PARAMETER, "AISpec without an InventoryParameterSpec")
        if len(inventories) > 1:
            raise Refused(Status.OVERFLOW_PARAMETER, "the reader runs one InventoryParameterSpec per AISpec")
        if inventories[0].fields[1] != 1:
            raise Refused(Status.FIELD_ERROR, f"air protocol {inventories[0].fields[1]} unsupported (C1G2 is 1)")
        self.transmit_power_dbm.update(self._transmit_powers(inventories[0].children))

    def _rospec_command(self, m: Message, now_us: int) -> None:
        spec_id = m.fields[0]
        if spec_id == 0 and m.type in (Msg.DELETE_ROSPEC, Msg.ENABLE_ROSPEC, Msg.DISABLE_ROSPEC):
            if m.type == Msg.DELETE_ROSPEC and self.refuse_delete_all:
                raise Refused(Status.PARAMETER_ERROR, "ROSpec 0 not supported")
            for one in list(self.rospecs):
                self._apply(m.type, self.rospecs[one], now_us)
            return
        spec = self.rospecs.get(spec_id)
        if spec is None:
            raise Refused(Status.FIELD_ERROR, f"no ROSpec {spec_id}")
        self._apply(m.type, spec, now_us)

    def _apply(self, kind: int, spec: RoSpec, now_us: int) -> None:
        if kind == Msg.ENABLE_ROSPEC:
            if spec.state == DISABLED:
                spec.state = INACTIVE
                if spec.start_kind == 1:
                    self._start(spec, now_us)
                elif spec.start_kind == 2:
                    spec.next_start_us = self._first_periodic_start(spec, now_us)
        elif kind == Msg.START_ROSPEC:
            if spec.state == DISABLED:
                raise Refused(Status.FIELD_ERROR, f"ROSpec {spec.spec_id} is disabled")
            if spec.state == INACTIVE:
                self._start(spec, now_us)
                if spec.state != ACTIVE:
                    raise Refused(Status.FIELD_ERROR, f"ROSpec {spec.spec_id}: a ROSpec of higher priority runs")
        elif kind == Msg.STOP_ROSPEC:
            if spec.state != ACTIVE:
                raise Refused(Status.FIELD_ERROR, f"ROSpec {spec.spec_id} is not active")
            self._end(spec, now_us)
        elif kind == Msg.DISABLE_ROSPEC:
            if spec.state == ACTIVE:
                self._end(spec, now_us)
            spec.state = DISABLED
            spec.next_start_us = None
        elif kind == Msg.DELETE_ROSPEC:
            if spec.state == ACTIVE:
                self._end(spec, now_us)
            del self.rospecs[spec.spec_id]

    def _active(self) -> RoSpec | None:
        return next((s for s in self.rospecs.values() if s.state == ACTIVE), None)

    def _start(self, spec: RoSpec, now_us: int) -> None:
        """Start a ROSpec; one of higher priority (lower number) preempts the active one."""
        active = self._active()
        if active is not None and active is not spec:
            if spec.priority >= active.priority:
                return  # not started: the active ROSpec keeps the antennas
            self._end(active, now_us, preempted_by=spec.spec_id)
        spec.state = ACTIVE
        spec.started_us = now_us
        self._begin_aispec(spec, now_us)
        if spec.stop_kind == 1:
            self.timed_runs += 1
            if self.air is not None:
                spec.air_reads = list(self.air(now_us, now_us + spec.stop_duration_ms * 1000))
        self._event(now_us, Param(P.ROSPEC_EVENT, (0, spec.spec_id, 0)), Event.ROSPEC)

    def _end(self, spec: RoSpec, now_us: int, preempted_by: int = 0) -> None:
        spec.state = INACTIVE
        if spec.air_reads:  # stopped or preempted before its end: what it would have read is lost
            self.timed_runs_cut += 1
            spec.air_reads = []
        report = spec.report or self.report_spec
        if report.trigger in (1, 2):
            self._flush(report)
        self._event(now_us, Param(P.ROSPEC_EVENT, (2 if preempted_by else 1, spec.spec_id, preempted_by)), Event.ROSPEC)

    @staticmethod
    def _first_periodic_start(spec: RoSpec, now_us: int) -> int | None:
        """(UTCTimestamp, or the time of enabling) + Offset; a start already past is the next
        one of the period still to come, or, with no period, at once."""
        first = (spec.first_start_utc_us if spec.first_start_utc_us is not None else now_us) + spec.offset_ms * 1000
        if first < now_us and spec.period_ms:
            missed = -(-(now_us - first) // (spec.period_ms * 1000))
            first += missed * spec.period_ms * 1000
        return max(first, now_us) if spec.period_ms == 0 else first

    def _run_timers(self, now_us: int) -> None:
        """Periodic starts and Duration stops due by ``now_us``, each at its own time and in time
        order: a reader runs them on its own timer, however late the emulator's loop looks."""
        for _ in range(10_000):  # bounded: a long stall of the loop cannot spin it for ever
            active = self._active()
            stop_at = (
                active.started_us + active.stop_duration_ms * 1000
                if active is not None and active.stop_kind == 1
                else None
            )
            waiting = [s for s in self.rospecs.values() if s.state == INACTIVE and s.next_start_us is not None]
            starter = min(waiting, key=lambda s: (s.next_start_us, s.priority), default=None)
            start_at = starter.next_start_us if starter is not None else None
            if active is not None and stop_at is not None and stop_at <= now_us:
                if start_at is None or stop_at <= start_at:
                    self._observe_air(active, stop_at)
                    if active.state == ACTIVE:
                        self._end(active, stop_at)
                    continue
            if starter is None or start_at is None or start_at > now_us:
                return
            period_us = starter.period_ms * 1000
            starter.next_start_us = start_at + period_us if period_us else None
            self._start(starter, start_at)

    def _observe_air(self, spec: RoSpec, now_us: int) -> None:
        """The reads the air model gave this timed run, reported as it ends."""
        reads, spec.air_reads = spec.air_reads, []
        for r in reads:
            self._observe(spec, r, now_us)
            if self._observation_done(spec):
                self._aispec_done(spec, r.first_seen_us)
                if spec.state != ACTIVE:
                    return

    def _check_stops(self, spec: RoSpec, now_us: int) -> None:
        """Time-based stops: the ROSpec's, then its AISpec's."""
        elapsed_ms = (now_us - spec.started_us) / 1000
        if (spec.stop_kind == 1 and elapsed_ms >= spec.stop_duration_ms) or (
            spec.stop_kind == 2 and spec.stop_gpi is not None and 0 < spec.stop_gpi.timeout_ms <= elapsed_ms
        ):
            self._end(spec, now_us)
            return
        ai_ms = (now_us - spec.ai_started_us) / 1000
        done = spec.ai_stop_kind == 1 and ai_ms >= spec.ai_duration_ms
        done = done or (spec.ai_stop_kind == 2 and spec.ai_gpi is not None and 0 < spec.ai_gpi.timeout_ms <= ai_ms)
        o = spec.observation
        if spec.ai_stop_kind == 3 and o is not None:
            done = done or (0 < o.timeout_ms <= ai_ms)
            done = done or (o.kind in (1, 4) and (now_us - spec.last_new_us) / 1000 >= o.quiet_ms)
            # an "attempt" is one inventory round; the emulator runs one round per report cycle
            done = done or (o.kind == 2 and spec.attempts >= max(o.attempts, 1))
        if done:
            self._aispec_done(spec, now_us)

    def _observation_done(self, spec: RoSpec) -> bool:
        o = spec.observation
        if spec.ai_stop_kind != 3 or o is None:
            return False
        return (o.kind == 0 and spec.observations >= max(o.tags, 1)) or (
            o.kind == 3 and len(spec.seen) >= max(o.tags, 1)
        )

    def _aispec_done(self, spec: RoSpec, now_us: int) -> None:
        """The AISpec ended. Under a Null ROSpec stop trigger the reader runs its spec list again
        until told to stop, as Impinj readers do (clients such as sllurp end an AISpec after N
        tags to get a report every N and rely on it); under a Duration or GPI stop, a spec list
        that has run to its end ends the ROSpec."""
        report = spec.report or self.report_spec
        if self.events[Event.AISPEC]:
            self._event(now_us, Param(P.AISPEC_EVENT, (0, spec.spec_id, 1)))
        if spec.stop_kind != 0:
            self._end(spec, now_us)
            return
        if report.trigger == 1:
            self._flush(report)
        self._begin_aispec(spec, now_us)

    def _begin_aispec(self, spec: RoSpec, now_us: int) -> None:
        spec.ai_started_us = spec.last_new_us = now_us
        spec.seen, spec.observations, spec.attempts = set(), 0, 0

    # -- reads and reports ---------------------------------------------------------------------
    def _observe(self, spec: RoSpec, r, now_us: int) -> None:
        self.reads_reported += 1
        spec.observations += 1
        if r.epc not in spec.seen:
            spec.seen.add(r.epc)
            spec.last_new_us = now_us
        report = spec.report or self.report_spec
        access = self._access_for(spec, r)
        pc_and_crc = _epc_bank(r.epc)[2:] if report.pc_and_crc else None
        read_result = 0
        view = r
        if access is not None:
            memory = r.user_memory if access.bank == 3 else None
            words = None
            if memory is not None and access.word_pointer + access.word_count <= len(memory):
                words = list(memory[access.word_pointer : access.word_pointer + (access.word_count or len(memory))])
            read_result = 0 if words is not None else 4  # 4: memory overrun
            view = llrp.TagReport(
                r.antenna_id, r.epc, r.first_seen_us, r.channel_index, r.phase_raw, r.rssi_centi_dbm, r.doppler_raw,
                words,
            )  # fmt: skip
            access.executed += 1
            if access.stop_after and access.executed >= access.stop_after:
                del self.access[access.spec_id]  # an AccessSpec that ran its count is deleted
        encoded = llrp.encode_tag_report(
            view,
            phase=self.extensions and report.phase,
            peak_rssi=self.extensions and report.peak_rssi,
            doppler=self.extensions and report.doppler,
            access_spec_id=None if access is None else access.spec_id,
            op_spec_id=1 if access is None else access.op_spec_id,
            content=report.content,
            rospec_id=spec.spec_id,
            read_result=read_result,
            pc_and_crc=pc_and_crc,
        )
        if len(self._held) == self._held.maxlen:
            self.held_dropped += 1
        self._held.append(encoded)
        if report.trigger in (1, 2) and report.every_n and len(self._held) >= report.every_n:
            self._flush(report)

    def _access_for(self, spec: RoSpec, r) -> AccessSpec | None:
        for access in self.access.values():  # in the order they were added, as LLRP has it
            if not access.enabled or access.rospec_id not in (0, spec.spec_id):
                continue
            if access.antenna not in (0, r.antenna_id):
                continue
            if all(_target_matches(t, r.epc) for t in access.targets):
                return access
        return None

    def _flush(self, report: ReportSpec) -> None:
        n = report.every_n or len(self._held)
        held = list(self._held)
        self._held.clear()
        for i in range(0, len(held), max(n, 1)):
            self._pending.append(llrp.ro_access_report(self._msg_id(), held[i : i + n]))

    def _flush_held(self) -> None:
        held = list(self._held)
        self._held.clear()
        self._pending.append(llrp.ro_access_report(self._msg_id(), held))

    def _event(self, now_us: int, event: Param, kind: int | None = None) -> None:
        if kind is not None and not self.events[kind]:
            return
        data = Param(P.READER_EVENT_NOTIFICATION_DATA, (), (Param(P.UTC_TIMESTAMP, (now_us,)), event))
        self._pending.append(llrp.encode_message(Message(Msg.READER_EVENT_NOTIFICATION, self._msg_id(), (), (data,))))

    # -- AccessSpecs ---------------------------------------------------------------------------
    def _add_accessspec(self, m: Message) -> None:
        spec = m.find(P.ACCESSSPEC)
        if not isinstance(spec, Param):
            raise Refused(Status.MISSING_PARAMETER, "ADD_ACCESSSPEC without an AccessSpec")
        spec_id, antenna, protocol, state, rospec_id = spec.fields
        if spec_id == 0 or spec_id in self.access:
            raise Refused(Status.FIELD_ERROR, f"AccessSpecID {spec_id} is reserved or exists")
        if state & 0x80 or state & 0x01:
            raise Refused(Status.FIELD_ERROR, "an AccessSpec must be added disabled")
        if protocol != 1:
            raise Refused(Status.FIELD_ERROR, f"air protocol {protocol} unsupported (C1G2 is 1)")
        if antenna > self.identity.antennas:
            raise Refused(Status.FIELD_ERROR, f"no antenna {antenna}")
        if len(self.access) >= self.identity.max_accessspecs:
            raise Refused(Status.OVERFLOW_PARAMETER, f"the reader holds at most {self.identity.max_accessspecs}")
        command = spec.find(P.ACCESS_COMMAND)
        stop = spec.find(P.ACCESSSPEC_STOP_TRIGGER)
        if not isinstance(command, Param) or not isinstance(stop, Param):
            raise Refused(Status.MISSING_PARAMETER, "AccessSpec needs an AccessCommand and a stop trigger")
        tag_spec = command.find(P.C1G2_TAG_SPEC)
        if not isinstance(tag_spec, Param):
            raise Refused(Status.MISSING_PARAMETER, "AccessCommand without a C1G2TagSpec")
        targets = tuple(
            ((t.fields[0] >> 6) & 3, bool(t.fields[0] & 0x20), t.fields[1], t.fields[2], t.fields[3])
            for t in tag_spec.children
            if isinstance(t, Param) and t.type == P.C1G2_TARGET_TAG
        )
        ops = [p for p in command.children if p is not tag_spec]
        reads = [p for p in ops if isinstance(p, Param) and p.type == P.C1G2_READ]
        if len(ops) != 1 or len(reads) != 1:
            kinds = [p.type for p in ops]
            raise Refused(Status.UNSUPPORTED_PARAMETER, f"one C1G2Read per AccessSpec is supported (got {kinds})")
        op_spec_id, _, bank_bits, pointer, count = reads[0].fields
        bank = bank_bits >> 6
        if bank != 3:
            raise Refused(Status.UNSUPPORTED_PARAMETER, f"memory bank {bank} is not emulated (user memory is 3)")
        self.access[spec_id] = AccessSpec(
            spec_id, antenna, rospec_id, targets, op_spec_id, bank, pointer, count,
            stop.fields[1] if stop.fields[0] == 1 else 0, spec,
        )  # fmt: skip

    def _accessspec_command(self, m: Message) -> None:
        spec_id = m.fields[0]
        if spec_id == 0:
            chosen = list(self.access.values())
        elif spec_id in self.access:
            chosen = [self.access[spec_id]]
        else:
            raise Refused(Status.FIELD_ERROR, f"no AccessSpec {spec_id}")
        for access in chosen:
            if m.type == Msg.DELETE_ACCESSSPEC:
                del self.access[access.spec_id]
            else:
                access.enabled = m.type == Msg.ENABLE_ACCESSSPEC
