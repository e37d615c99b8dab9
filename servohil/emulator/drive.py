"""One emulated CiA 402 drive: services on a node, as the canopen package builds one,
over the object dictionary of its EDS (our own drive.eds, or any drive's EDS or DCF).

- `NmtSlave` (node.py): the NMT state; boot-up, reset node, reset communication here;
- the SDO server (`protocol.sdo.SdoServer`) over the dictionary's values, which asks
  the services before a write and tells them after one;
- `PdoService`: every RPDO and TPDO the dictionary defines, as their parameters say;
- `HeartbeatProducer`, `HeartbeatConsumer`, `CommunicationWatchdogs`: the timers;
- `EmcyProducer`: EMCY frames, error register, error field;
- `Cia402Device`: the power state machine, cst, the stop reactions, the statusword;
- `PlantAxis` behind it, and `DriveUnits` between them (the plant is in SI, the
  dictionary in the drive's units).

No I/O: the process hands in decoded requests with their receipt time (time.monotonic)
and sends what the node returns.

At each SYNC, in this order:

1. `sync_sample`: advance the plant by dt with the torque applied since the previous SYNC
   (nothing on the first SYNC); dt is one cycle in lockstep, the wall time in realtime
   (clock.py).  Latch 0x6064 position, 0x606C velocity, check the position limits, send
   the synchronous TPDOs due.
2. `sync_apply`: act on the synchronous RPDO data received since the previous SYNC
   (controlword into the CiA 402 state machine, 0x6071 target torque, ...) and set the
   torque for the coming interval.

So the torque computed from the position latched at SYNC k acts from SYNC k+1, as in
`servohil simulate --delay 1`, and a lockstep run reproduces it bit for bit.

A communication timeout (watchdogs.py, heartbeat.py) sends an EMCY (0x8100 SYNC, 0x8250
RPDO, 0x8130 heartbeat), sets 0x603F/0x1001 and reacts as the abort connection option
code says (CiA 402-2 object 0x6007: 0 none, 1 fault, 2 disable voltage, 3 quick stop;
fault without the object); the error goes away when the messages come back, unless it
faulted the drive.  In NMT stopped the plant still advances at SYNC (time passes for the
machine) but no PDO, SDO or EMCY is exchanged.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from servohil.plant.machine import Axis
from servohil.protocol import objects as obj
from servohil.protocol.cia402 import DISABLE_VOLTAGE, State
from servohil.protocol.emcy import EmcyCode, ErrorRegister
from servohil.protocol.frames import (
    HEARTBEAT_BASE,
    SDO_REQUEST_BASE,
    SDO_RESPONSE_BASE,
    Heartbeat,
    NmtCommand,
    NmtRequest,
    NmtState,
    encode_sdo_response,
    message,
)
from servohil.protocol.od import ObjectDictionary, OdValues, Value, load_od
from servohil.protocol.pdo import PdoLengthError, channel_of
from servohil.protocol.sdo import SdoServer
from servohil.protocol.sdo_abort import AbortCode

from . import emcy_producer, watchdogs
from .cia402_device import Cia402Device
from .clock import Clock
from .dictionary import (
    DEFAULT_TIMEOUT_PERIODS,
    NOT_COMMISSIONED,
    Commissioning,
    check_drive_dictionary,
    commissioned_defaults,
    is_own,
)
from .emcy_producer import EmcyProducer
from .events import EventLog
from .heartbeat import CONSUMER, PRODUCER, HeartbeatConsumer, HeartbeatProducer
from .node import NMT_NAMES, NmtSlave, Out, Outbox, Reply
from .pdo_service import PdoService
from .plant_axis import PlantAxis
from .units import FACTOR_INDICES, DriveUnits, clamp_i32, torque_nm, wrap_i32
from .watchdogs import CommunicationWatchdogs

TIMEOUT_CODES = {
    "sync": EmcyCode.COMMUNICATION,
    "rpdo": EmcyCode.RPDO_TIMEOUT,
    "heartbeat": EmcyCode.HEARTBEAT_OR_LIFE_GUARD,
}
COMM_ERROR_REGISTER = ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION


class DriveNode:
    """A CiA 402 drive with one plant axis behind it, as its object dictionary says."""

    def __init__(self, axis: Axis, clock: Clock, events: EventLog | None = None,
                 od: ObjectDictionary | None = None,
                 setup: Commissioning = NOT_COMMISSIONED) -> None:
        od = od if od is not None else load_od()
        check_drive_dictionary(od)
        self.node_id = axis.node_id
        self.clock = clock
        self.own = is_own(od)
        self.events = events if events is not None else EventLog(axis.node_id, 0.0)
        self.values = OdValues(od, self.node_id, commissioned_defaults(od, axis, setup))
        self.outbox = Outbox()
        self.nmt = NmtSlave(self.events)
        self.plant_axis = PlantAxis(axis, clock, self.events, self.reading)
        self.units = DriveUnits.from_values(self.values, axis.encoder_counts)
        self._counts = 0
        self.emcy = EmcyProducer(self.values, self.node_id, self.events, self.nmt, self.outbox)
        self.device = Cia402Device(self.values, self.events, self.emcy, self._drive_torque,
                                   self._entered)
        self.pdos = PdoService(self.values, self.events, self.outbox)
        self.heartbeat = HeartbeatProducer(self.values, self.node_id, self.nmt, self.outbox)
        self.consumer = HeartbeatConsumer(self.values)
        tolerance = setup.timeout_periods or DEFAULT_TIMEOUT_PERIODS
        self.watchdogs = CommunicationWatchdogs(
            self.values, obj.COMMUNICATION_TIMEOUT_PERIODS if self.own else None, tolerance)
        self.sdo = self._sdo_server()
        self.syncs = 0
        self.comm_error: str | None = None
        """The timeout cause while its error stands."""
        self.on_cob_ids_changed: Callable[[], None] | None = None
        """Called when the COB-IDs the node consumes or produces change."""
        self._now = 0.0
        self._read_scales()
        self._has = {key: key in self.values for key in (
            obj.POSITION_ACTUAL, obj.VELOCITY_ACTUAL, (0x6063, 0))}
        self._init_communication(0.0)
        self.device.apply(0.0)

    def _sdo_server(self) -> SdoServer:
        return SdoServer(self.values, self.node_id, self._refuse, self._written)

    # --- what the rest of the emulator reads -----------------------------------------

    @property
    def state(self) -> State:
        """The CiA 402 state."""
        return self.device.state

    @property
    def torque_permille(self) -> int:
        return self.device.permille

    @property
    def torque_nm(self) -> float:
        return self.plant_axis.torque

    @property
    def plant(self):
        return self.plant_axis.state

    @property
    def plant_time(self) -> float:
        return self.plant_axis.time

    @property
    def p(self):
        return self.plant_axis.p

    @property
    def cog(self):
        return self.plant_axis.cog

    @property
    def encoder_counts(self) -> int:
        """The motor encoder's last reading (physical counts, INTEGER32-wrapped)."""
        return wrap_i32(self._counts)

    def cycle_us(self) -> int:
        """0x1006 (0 where the dictionary has none: the clock's own period)."""
        return self._cycle

    def _read_scales(self) -> None:
        """0x1006 and 0x6076, which every SYNC uses (after a reset or a write)."""
        v = self.values
        self._cycle = (v.get_int(*obj.COMMUNICATION_CYCLE_PERIOD)
                       if obj.COMMUNICATION_CYCLE_PERIOD in v else 0)
        self._rated = v.get_int(*obj.RATED_TORQUE) if obj.RATED_TORQUE in v else 0

    def consumed_cob_ids(self) -> dict[int, str]:
        """COB-ID -> frame class of what this node takes from the bus (besides NMT, SYNC)."""
        ids = {SDO_REQUEST_BASE + self.node_id: "sdo"}
        ids.update(dict.fromkeys(self.pdos.consumed_cob_ids(), "rpdo"))
        ids.update(dict.fromkeys(self.consumer.cob_ids(), "heartbeat"))
        return ids

    def produced_cob_ids(self) -> set[int]:
        """COB-IDs this node may send (multicast loops them back; they are no bad frames)."""
        return ({SDO_RESPONSE_BASE + self.node_id, HEARTBEAT_BASE + self.node_id}
                | self.emcy.produced_cob_ids() | self.pdos.produced)

    def _cob_ids_changed(self) -> None:
        if self.on_cob_ids_changed is not None:
            self.on_cob_ids_changed()

    def _take(self) -> Out:
        return self.outbox.take()

    # --- NMT (CiA 301 NMT state machine) --------------------------------------------

    def boot(self, now: float) -> Out:
        """Boot-up message, then NMT pre-operational (CiA 301: Initialisation ends so)."""
        self._boot(now)
        return self._take()

    def _boot(self, now: float) -> None:
        self.outbox.add("bootup", message(HEARTBEAT_BASE + self.node_id, b"\x00"))
        self._set_nmt(NmtState.PRE_OPERATIONAL, now)
        self.heartbeat.configure(now)

    def handle_nmt(self, request: NmtRequest, now: float) -> Out:
        if self.nmt.state is None or not request.addresses(self.node_id):
            return self._take()
        command = request.command
        if command is NmtCommand.START:
            self._set_nmt(NmtState.OPERATIONAL, now)
        elif command is NmtCommand.STOP:
            if self.nmt.state is not NmtState.STOPPED:
                self._set_nmt(NmtState.STOPPED, now)
                self.device.abort_connection(now, "nmt stopped", timeout=False)
        elif command is NmtCommand.ENTER_PRE_OPERATIONAL:
            self._set_nmt(NmtState.PRE_OPERATIONAL, now)
        elif command is NmtCommand.RESET_NODE:
            self._reset_node(now)
        elif command is NmtCommand.RESET_COMMUNICATION:
            self._reset_communication(now)
        return self._take()

    def _set_nmt(self, state: NmtState | None, now: float) -> None:
        was = self.nmt.enter(state, now)
        if was is state:
            return
        self.sdo.operational = state is NmtState.OPERATIONAL
        if was is NmtState.OPERATIONAL:  # leaving operational
            self.pdos.pending = None
            self.watchdogs.rpdo_seen = False
        if state is NmtState.OPERATIONAL:
            self.pdos.restart()
            self._events_changed(now)

    def _reset_node(self, now: float) -> None:
        """Reset application: every object back to its default, CiA 402 Switch On Disabled,
        torque 0; the plant keeps its physical state; then boot again."""
        self.events.record(now, "nmt_reset", "node")
        self.device.reset(now)
        self.values.reset()
        self.device.reload()
        self._read_scales()
        self.comm_error = None
        self.pdos.pending = None
        self._reload_units()
        self.emcy.configure()
        self.device.apply(now)
        self._restart_communication(now)

    def _reset_communication(self, now: float) -> None:
        """Reset communication: 0x1000-0x1FFF to defaults (not the error register), boot."""
        self.events.record(now, "nmt_reset", "communication")
        self.device.abort_connection(now, "reset communication", timeout=False)
        values = self.values
        defaults = {**values.od.initial_values(self.node_id), **values.defaults}
        for key, value in defaults.items():
            if 0x1000 <= key[0] <= 0x1FFF and key != emcy_producer.ERROR_REGISTER:
                values.set(*key, value)
        self.emcy.configure()
        self._read_scales()
        self._restart_communication(now)

    def _restart_communication(self, now: float) -> None:
        """Through NMT Initialisation to pre-operational with a fresh SDO server."""
        self._set_nmt(None, now)
        self.sdo = self._sdo_server()
        self._init_communication(now)
        self._cob_ids_changed()
        self._boot(now)

    def _init_communication(self, now: float) -> None:
        self.pdos.configure(now)
        self.heartbeat.configure(now)
        self.consumer.configure()
        self.watchdogs.set_rpdo_deadlines(self.pdos.rpdo_deadlines())
        self.watchdogs.restart(now)

    # --- SDO ------------------------------------------------------------------------

    def handle_sdo(self, payload: bytes, now: float) -> Reply:
        if not self.nmt.serves_sdo:
            return Reply(self._take(), "sdo_not_served")
        self._now = now
        response = self.sdo.handle(payload)
        if response is not None:
            self.outbox.add("sdo", encode_sdo_response(self.node_id, response))
        self._events_changed(now)
        return self.outbox.reply()

    def _refuse(self, index: int, subindex: int, value: Value) -> AbortCode | None:
        """SdoServer hook: what the drive cannot take."""
        return (self.device.refuse(index, subindex, value)
                or self.emcy.refuse(index, subindex, value))

    def _written(self, index: int, subindex: int, value: Value) -> None:
        """SdoServer hook: the services react to a value stored."""
        now = self._now
        if index in (obj.COMMUNICATION_CYCLE_PERIOD[0], obj.RATED_TORQUE[0]):
            self._read_scales()
        if index in watchdogs.INDICES and (self.own or index == watchdogs.CYCLE[0]):
            self.watchdogs.configure(now)
        elif index == PRODUCER[0]:
            self.heartbeat.configure(now)
        elif index == CONSUMER:
            self.consumer.configure()
            self._cob_ids_changed()
        elif index in emcy_producer.INDICES:
            self.emcy.written(index, subindex)
            self._cob_ids_changed()
        elif channel_of(index) is not None:
            self.pdos.configure(now)
            self.watchdogs.set_rpdo_deadlines(self.pdos.rpdo_deadlines())
            self._cob_ids_changed()
        elif index in FACTOR_INDICES:
            self._reload_units()
        else:
            self.device.written(index, subindex, value, now)

    # --- PDO and SYNC ---------------------------------------------------------------

    def handle_rpdo(self, msg: can.Message, now: float) -> Reply:
        """An RPDO: kept for the next SYNC (types 0-240), acted on at once (254, 255)."""
        if self.nmt.state is not NmtState.OPERATIONAL:
            return Reply(self._take(), "rpdo_not_operational")
        rpdo = self.pdos.rpdos.get(msg.arbitration_id)
        if rpdo is None:
            return Reply(self._take(), "rpdo_disabled")
        try:
            fields = self.pdos.receive(rpdo, msg)
        except PdoLengthError as exc:
            self.emcy.send(now, exc.emcy_code, self.emcy.register)
            return Reply(self._take(), "rpdo_length")
        self.watchdogs.rpdo_arrived(msg.arbitration_id, now)
        if self.comm_error == "rpdo":
            self._clear_comm_error(now)
        if fields is not None:
            self.device.apply_fields(fields, now)
            self.device.apply(now)
            self._events_changed(now)
        return self.outbox.reply()

    def sync_sample(self, now: float, counter: int | None = None) -> Out:
        """SYNC step 1: advance the plant, latch position and velocity, send the TPDOs due."""
        if self.nmt.state is None:
            return self._take()
        self.syncs += 1
        self.watchdogs.sync_last = now
        if self.comm_error == "sync":
            self._clear_comm_error(now)
        axis = self.plant_axis
        counts, position, velocity = axis.advance_to(now, self._cycle) or self.reading(axis.state)
        self._counts = counts
        device = self.device
        device.time = axis.time
        device.last_sync_wall = now
        values, has = self.values, self._has
        if has[obj.POSITION_ACTUAL]:
            values.put(obj.POSITION_ACTUAL, position)
        if has[obj.VELOCITY_ACTUAL]:
            values.put(obj.VELOCITY_ACTUAL, velocity)
        if has[(0x6063, 0)]:
            values.put((0x6063, 0), wrap_i32(self.units.increments(counts)))
        if device.state is State.OPERATION_ENABLED:
            device.check_position_limits(position, now)  # before the TPDO: it shows Fault
        if self.nmt.state is NmtState.OPERATIONAL:
            self.pdos.on_sync(counter)
            if self.pdos.event_tpdos:
                self.pdos.on_change(now)
        return self.outbox.take()

    def _reload_units(self) -> None:
        """The factor objects changed (a write, a reset): convert anew from the next SYNC."""
        self.units = DriveUnits.from_values(self.values, self.plant_axis.axis.encoder_counts)
        self.plant_axis.discard_ahead()

    def reading(self, state) -> tuple[int, int, int]:
        """(encoder counts, 0x6064, 0x606C) the drive reads off a plant state."""
        axis, units = self.plant_axis, self.units
        counts = axis.encoder(state)
        return counts, wrap_i32(units.position(counts)), clamp_i32(units.velocity(state[1]))

    def sync_apply(self, now: float) -> Out:
        """SYNC step 2: act on the RPDO data received since the previous SYNC, set the torque."""
        if self.nmt.state is None:
            return self._take()
        fields = self.pdos.take_pending()
        if fields is None:
            if self._rpdo_watch_armed() and self.watchdogs.sync_without_rpdo():
                self._timeout("rpdo", now)
        else:
            self.device.apply_fields(fields, now)
        self.device.tick(now)
        self.device.apply(now)
        if self.pdos.event_tpdos:
            self._events_changed(now)
        return self._take()

    def handle_sync(self, now: float, counter: int | None = None) -> Out:
        """All of one SYNC for this node (sample, then apply)."""
        return self.sync_sample(now, counter) + self.sync_apply(now)

    def integrate_ahead(self) -> None:
        """Lockstep: the next period integrated while the master computes (plant_axis.py)."""
        if self.nmt.state is not None:
            self.plant_axis.integrate_ahead(self._cycle)

    def _events_changed(self, now: float) -> None:
        """Event-driven TPDOs whose data changed go out (operational only)."""
        if self.pdos.event_tpdos and self.nmt.operational:
            self.pdos.on_change(now)

    def _drive_torque(self, permille: int, now: float) -> None:
        """The device's torque onto the shaft, in the drive's units and polarity."""
        torque = torque_nm(permille * self.units.torque_sign, self._rated)
        self.plant_axis.set_torque(torque, now, self._cycle, integrate=self.nmt.state is not None)

    def _entered(self, state: State, number: int, now: float) -> None:
        """The device changed state: the watchdogs restart on enable, a fault reset
        acknowledges a communication error."""
        if state is State.OPERATION_ENABLED:
            self.watchdogs.since = now
            self.watchdogs.syncs_without_rpdo = 0
        if number == 15:
            self.comm_error = None

    def inject_fault(self, now: float, code: int) -> Out:
        """A drive fault of its own (fault injection): EMCY with ``code``, then Fault."""
        self.device.device_fault(now, code, ErrorRegister.GENERIC, f"drive fault 0x{int(code):04X}")
        return self._take()

    # --- communication errors -------------------------------------------------------

    def _timeout(self, cause: str, now: float) -> None:
        self.comm_error = cause
        self.events.record(now, "timeout", cause)
        self.emcy.raise_error(now, TIMEOUT_CODES[cause], COMM_ERROR_REGISTER)
        self.device.abort_connection(now, f"{cause} timeout", timeout=True)
        self.device.update_statusword()

    def _clear_comm_error(self, now: float) -> None:
        """The lost messages came back: a non-fault reaction's error goes away."""
        self.comm_error = None
        if self.device.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self.emcy.clear(now)
            self.device.update_statusword()

    # --- heartbeat and timers -------------------------------------------------------

    def handle_heartbeat(self, heartbeat: Heartbeat, now: float) -> Out:
        if self.consumer.heard(heartbeat.node_id, now):
            self.events.record(now, "heartbeat_consumer", f"armed by node {heartbeat.node_id}")
        if self.comm_error == "heartbeat" and heartbeat.node_id in self.consumer.timeouts:
            self._clear_comm_error(now)
        return self._take()

    def _watchdog_armed(self) -> bool:
        return (self.device.state is State.OPERATION_ENABLED and self.comm_error is None
                and self.nmt.serves_sdo)

    def _rpdo_watch_armed(self) -> bool:
        w = self.watchdogs
        return (w.rpdo_seen and w.sync_window > 0.0 and self.nmt.operational
                and self._watchdog_armed())

    def deadline(self) -> float:
        """The next time `poll` has something to do (monotonic seconds; inf: nothing)."""
        w = self.watchdogs
        t = min(self.heartbeat.next, w.sync_deadline(self._watchdog_armed()),
                self.consumer.deadline(), self.device.deadline())
        if w.rpdo_last and self._watchdog_armed():
            t = min(t, w.rpdo_deadline())
        if self.pdos.event_tpdos and self.nmt.operational:
            t = min(t, self.pdos.deadline())
        return t

    def poll(self, now: float) -> Out:
        """Timers: heartbeat production and consumption, watchdogs, ramps, event timers."""
        if self.nmt.state is None:
            return self._take()
        self.heartbeat.poll(now)
        w = self.watchdogs
        due = [(self.consumer.deadline(), "heartbeat"),
               (w.sync_deadline(self._watchdog_armed()), "sync")]
        if w.rpdo_last and self._watchdog_armed():
            due.append((w.rpdo_deadline(), "rpdo"))
        for when, cause in sorted(due):  # a process woken late names the first to expire
            if when > now:
                break
            if cause == "heartbeat":
                if self.consumer.expired(now):
                    self._timeout("heartbeat", now)
            elif cause == "sync":
                if now >= w.sync_deadline(self._watchdog_armed()):
                    self._timeout("sync", now)
            elif self._watchdog_armed() and w.rpdos_overdue(now):
                self._timeout("rpdo", now)
        self.device.poll(now)
        self._events_changed(now)
        return self._take()

    def shutdown(self, now: float) -> Out:
        """The process stops: disable voltage, torque 0."""
        self.events.record(now, "shutdown", "")
        device = self.device
        device.command(DISABLE_VOLTAGE, device.cw_previous, now, "shutdown")
        device.apply(now)
        return self._take()

    # --- reporting ------------------------------------------------------------------

    def summary(self) -> dict:
        v = self.values
        return {
            "nmt": NMT_NAMES[self.nmt.state],
            "cia402": self.device.state.value,
            "eds": v.od.source,
            "events": self.events.entries,
            "emcy": self.events.emcy,
            "final_torque_permille": self.device.permille,
            "theta_rad": float(self.plant[0]),
            "omega_rad_s": float(self.plant[1]),
            "position_counts": (v.get_int(*obj.POSITION_ACTUAL)
                                if self._has[obj.POSITION_ACTUAL] else None),
            "plant_time_s": self.plant_time,
            "syncs": self.syncs,
        }
