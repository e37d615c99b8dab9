"""One emulated CiA 402 drive node and its plant: NMT, SDO, PDO, SYNC, heartbeat, EMCY.

No I/O: the process hands in decoded requests with their receipt time (time.monotonic)
and sends what the node returns, a list of (frame class, can.Message).

At each SYNC (CiA 301 synchronous PDOs, transmission type 1..240 in 0x1400/0x1800 sub 2),
in this order:

1. `sync_sample`: advance the plant by dt with the torque applied since the previous SYNC
   (nothing on the first SYNC); dt is one cycle in lockstep, the wall time in realtime
   (clock.py).  Latch 0x6064 = encoder counts, 0x606C = counts/s, and send TPDO1.
2. `sync_apply`: apply the RPDO1 received since the previous SYNC (controlword into the
   CiA 402 state machine, target torque 0x6071) and set the torque for the coming interval:
   in Operation Enabled with 0x6061 = 10 (cst, CiA 402 "cyclic synchronous torque"),
   clamp(0x6071, ±0x6072) per mille of 0x6076, else 0.

So the torque computed from the position latched at SYNC k acts from SYNC k+1, as in
`servohil simulate --delay 1`, and a lockstep run reproduces it bit for bit.

Communication watchdogs, armed only by the master (CiA 301 leaves them off by default),
with N = 0x2100 (0 = off) and T = 0x1006 (0 = off), while Operation Enabled:

- SYNC: none for N·T of wall time;
- RPDO1: N SYNCs in a row without an RPDO1 between them (armed by the first RPDO1 since
  NMT start, so a master that controls by SDO only is not watched; counted in SYNCs so
  that it fires only while SYNC runs and a lost master is reported as SYNC loss);
- heartbeat, in any state: the consumer 0x1016 (CiA 301 heartbeat protocol; armed by
  the producer's first heartbeat; wall time).

Each sends an EMCY (0x8100, 0x8250, 0x8130), sets 0x603F/0x1001 and reacts as the abort
connection option code says (CiA 402-2 object 0x6007: 0 none, 1 fault, 2 disable
voltage, 3 quick stop).  The emulator has no speed loop, so every quick stop or fault
reaction is "torque off at once" and completes immediately (transitions 11+12, 13+14).

Software position limits 0x607D (CiA 402-2, sub 1 min, sub 2 max, in counts of 0x6064):
min = max = 0, the default, means no limits.  Otherwise, in Operation Enabled, a position
actual latched at SYNC outside [min, max] faults the drive: EMCY 0x8612 (CiA 402 error
code "reference limit"), 0x603F, Fault, torque off at once.  A window with min > max
holds no position, so an enabled drive faults at once (it fails closed).  As for every
fault, only a fault reset (controlword bit 7 rising, transition 15) leaves Fault; a
drive enabled again outside the window faults again at the next SYNC.

In NMT stopped the plant still advances at SYNC (time passes for the machine) but no
PDO, SDO or EMCY is exchanged.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import can

from servohil.plant import dynamics
from servohil.plant.machine import Axis
from servohil.protocol import objects as obj
from servohil.protocol.cia402 import (
    DISABLE_VOLTAGE,
    QUICK_STOP,
    State,
    fault,
    fault_reaction_done,
    quick_stop_reaction,
    statusword,
    transition,
)
from servohil.protocol.emcy import EmcyCode, ErrorRegister, encode_emcy
from servohil.protocol.frames import (
    HEARTBEAT_BASE,
    Heartbeat,
    NmtCommand,
    NmtRequest,
    NmtState,
    encode_heartbeat,
    encode_sdo_response,
    message,
)
from servohil.protocol.od import ObjectDictionary, OdValues, Value, load_od
from servohil.protocol.pdo import RPDO1, TPDO1, PdoLayout, PdoLengthError, channel_of
from servohil.protocol.sdo import SdoServer
from servohil.protocol.sdo_abort import AbortCode

from .clock import MAX_REALTIME_STEP_S, Clock
from .events import EventLog

Out = list[tuple[str, can.Message]]
"""Frames for the process to send: (frame class for the counters, message)."""

NMT_NAMES = {
    None: "initialising",
    NmtState.PRE_OPERATIONAL: "pre-operational",
    NmtState.OPERATIONAL: "operational",
    NmtState.STOPPED: "stopped",
}
CST = obj.MODE_CYCLIC_SYNCHRONOUS_TORQUE
ACCEPTED_MODES = (0, CST)
"""0x6060 values the drive takes: no mode, cyclic synchronous torque."""
TIMEOUT_CODES = {
    "sync": EmcyCode.COMMUNICATION,
    "rpdo": EmcyCode.RPDO_TIMEOUT,
    "heartbeat": EmcyCode.HEARTBEAT_OR_LIFE_GUARD,
}
POSITIVE_TORQUE_LIMIT = (0x60E0, 0)
NEGATIVE_TORQUE_LIMIT = (0x60E1, 0)
COMM_ERROR_REGISTER = ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION
TWO_PI = 2.0 * math.pi
_I32 = 1 << 31


class Ignored(Exception):
    """A well-formed frame the node does not take in its current state (counted by reason)."""

    def __init__(self, reason: str, out: Out | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.out: Out = out or []
        """Frames to send all the same (e.g. the EMCY for a PDO length error)."""


def wrap_i32(value: int) -> int:
    """Two's-complement wrap into INTEGER32, as a multi-turn position counter rolls over."""
    return ((value + _I32) & 0xFFFF_FFFF) - _I32


def clamp_i32(value: int) -> int:
    return max(-_I32, min(_I32 - 1, value))


class DriveNode:
    """A CiA 402 drive in cyclic synchronous torque mode with one plant axis behind it."""

    def __init__(
        self,
        axis: Axis,
        clock: Clock,
        events: EventLog | None = None,
        od: ObjectDictionary | None = None,
    ) -> None:
        self.axis = axis
        self.node_id = axis.node_id
        self.clock = clock
        self.events = events if events is not None else EventLog(axis.node_id, 0.0)
        self.values = OdValues(od if od is not None else load_od(), self.node_id)
        self.p, self.cog = axis.kernel_params()
        self.cpr = axis.encoder_counts
        self.plant = dynamics.initial_state()
        """dynamics state ([θ, ω, z, table side, time, commands]): at rest at 0, survives
        NMT resets."""
        self._ahead: tuple[tuple[float, float, int], object, tuple[int, int]] | None = None
        """`integrate_ahead`'s ((torque, dt, substeps), state one period on, its reading)."""
        self.plant_time = 0.0
        self.nmt: NmtState | None = None
        self.state = State.SWITCH_ON_DISABLED  # transitions 0 and 1 done at power-on
        self.torque_permille = 0
        self.torque_nm = 0.0
        self.syncs = 0
        self.on_cob_ids_changed: Callable[[], None] | None = None
        """Called when the COB-IDs the node consumes change (RPDO remap, 0x1016)."""
        self.rpdo_layout: PdoLayout | None = None
        self.tpdo_layout: PdoLayout | None = None
        self._rpdo_live: PdoLayout | None = None  # the layouts while valid
        self._tpdo_live: PdoLayout | None = None
        self._statusword_of: tuple[State, bool] | None = None
        self._out: Out = []
        self._now = 0.0
        self._plant_wall: float | None = None  # wall time the plant is integrated up to
        self._cw_previous = 0
        self._pending: dict | None = None  # RPDO1 fields received since the last SYNC
        self._tpdo_syncs = 0
        self._tpdo_last: bytes | None = None
        self._comm_error: str | None = None  # the timeout cause while its error stands
        self._apply_scaling()
        self.sdo = SdoServer(self.values, self.node_id, self._refuse, self._written)
        self._init_communication(0.0)

    # --- set-up ---------------------------------------------------------------------------

    def _apply_scaling(self) -> None:
        """0x6076, 0x6072, 0x608F from the plant axis (the drive's motor data)."""
        a = self.axis
        v = self.values
        v.set(*obj.RATED_TORQUE, round(a.rated_torque * 1000))
        limit = min(0xFFFF, math.floor(a.max_torque / a.rated_torque * 1000))
        for key in (obj.MAX_TORQUE, POSITIVE_TORQUE_LIMIT, NEGATIVE_TORQUE_LIMIT):
            v.set(*key, limit)
        v.set(*obj.ENCODER_INCREMENTS, a.encoder_counts)
        v.set(*obj.MOTOR_REVOLUTIONS, 1)
        self._statusword_of = None
        self._update_statusword()

    def _init_communication(self, now: float) -> None:
        self._read_layouts()
        self._configure_heartbeat(now)
        self._configure_consumer()
        self._configure_watchdog(now)
        self._sync_last = -math.inf
        self._syncs_without_rpdo = 0
        self._rpdo_seen = False

    def _read_layouts(self) -> None:
        for channel in (RPDO1, TPDO1):
            try:
                layout: PdoLayout | None = PdoLayout.from_values(self.values, channel)
            except ValueError:
                layout = None
            live = layout if layout is not None and layout.valid else None
            if channel is RPDO1:
                self.rpdo_layout, self._rpdo_live = layout, live
            else:
                self.tpdo_layout, self._tpdo_live = layout, live

    def _configure_heartbeat(self, now: float) -> None:
        ms = self.values.get_int(*obj.PRODUCER_HEARTBEAT_TIME)
        self._hb_period = ms / 1000.0
        self._hb_next = now + self._hb_period if ms else math.inf

    def _configure_consumer(self) -> None:
        producer, ms = obj.split_consumer_heartbeat_entry(
            self.values.get_int(*obj.CONSUMER_HEARTBEAT_TIME)
        )
        self.heartbeat_producer = producer if producer and ms else None
        self._hb_timeout = ms / 1000.0
        self._hb_last: float | None = None  # armed by the producer's first heartbeat

    def _configure_watchdog(self, now: float) -> None:
        cycle = self.values.get_int(*obj.COMMUNICATION_CYCLE_PERIOD)
        self._watch_periods = self.values.get_int(*obj.COMMUNICATION_TIMEOUT_PERIODS)
        self._watch_s = cycle * 1e-6 * self._watch_periods
        self._watch_since = now
        self._syncs_without_rpdo = 0

    def consumed_cob_ids(self) -> dict[int, str]:
        """COB-ID -> frame class of what this node takes from the bus (besides NMT, SYNC)."""
        ids = {0x600 + self.node_id: "sdo"}
        if self.rpdo_layout is not None and self.rpdo_layout.valid:
            ids[self.rpdo_layout.cob_id] = "rpdo"
        if self.heartbeat_producer is not None:
            ids[HEARTBEAT_BASE + self.heartbeat_producer] = "heartbeat"
        return ids

    def produced_cob_ids(self) -> set[int]:
        """COB-IDs this node may send (multicast loops them back; they are no bad frames)."""
        ids = {0x580 + self.node_id, HEARTBEAT_BASE + self.node_id, self._emcy_cob_id()}
        if self.tpdo_layout is not None:
            ids.add(self.tpdo_layout.cob_id)
        return ids

    def _emcy_cob_id(self) -> int:
        return self.values.get_int(*obj.COB_ID_EMCY) & 0x7FF

    def _flush(self) -> Out:
        out, self._out = self._out, []
        return out

    # --- NMT (CiA 301 NMT state machine) --------------------------------------------------

    def boot(self, now: float) -> Out:
        """Boot-up message, then NMT pre-operational (CiA 301: Initialisation ends so)."""
        self._boot(now)
        return self._flush()

    def _boot(self, now: float) -> None:
        self._out.append(("bootup", message(HEARTBEAT_BASE + self.node_id, b"\x00")))
        self._set_nmt(NmtState.PRE_OPERATIONAL, now)
        self._configure_heartbeat(now)

    def handle_nmt(self, request: NmtRequest, now: float) -> Out:
        if self.nmt is None or not request.addresses(self.node_id):
            return self._flush()
        command = request.command
        if command is NmtCommand.START:
            self._set_nmt(NmtState.OPERATIONAL, now)
        elif command is NmtCommand.STOP:
            if self.nmt is not NmtState.STOPPED:
                self._set_nmt(NmtState.STOPPED, now)
                self._abort_connection(now, "nmt stopped")
        elif command is NmtCommand.ENTER_PRE_OPERATIONAL:
            self._set_nmt(NmtState.PRE_OPERATIONAL, now)
        elif command is NmtCommand.RESET_NODE:
            self._reset_node(now)
        elif command is NmtCommand.RESET_COMMUNICATION:
            self._reset_communication(now)
        return self._flush()

    def _set_nmt(self, state: NmtState, now: float) -> None:
        if state is self.nmt:
            return
        was = self.nmt
        self.nmt = state
        self.sdo.operational = state is NmtState.OPERATIONAL
        self.events.record(now, "nmt", f"{NMT_NAMES[was]} -> {NMT_NAMES[state]}")
        self._leave_operational(was)
        if state is NmtState.OPERATIONAL:
            self._tpdo_syncs = 0
            self._tpdo_last = None

    def _leave_operational(self, was: NmtState | None) -> None:
        if was is NmtState.OPERATIONAL:
            self._pending = None
            self._rpdo_seen = False

    def _reset_node(self, now: float) -> None:
        """Reset application: every object back to its default, CiA 402 Switch On Disabled,
        torque 0; the plant keeps its physical state; then boot again."""
        self.events.record(now, "nmt_reset", "node")
        if self.state is not State.SWITCH_ON_DISABLED:
            self._enter(State.SWITCH_ON_DISABLED, 0, now, "reset node")
        self.values.reset()
        self._cw_previous = 0
        self._pending = None
        self._comm_error = None
        self._apply_scaling()
        self._apply_torque(now)
        self._restart_communication(now)

    def _reset_communication(self, now: float) -> None:
        """Reset communication: 0x1000-0x1FFF to defaults (not the error register), boot."""
        self.events.record(now, "nmt_reset", "communication")
        self._abort_connection(now, "reset communication")
        defaults = self.values.od.initial_values(self.node_id)
        for key, value in defaults.items():
            if 0x1000 <= key[0] <= 0x1FFF and key != obj.ERROR_REGISTER:
                self.values.set(*key, value)
        self._restart_communication(now)

    def _restart_communication(self, now: float) -> None:
        """Through NMT Initialisation to pre-operational with a fresh SDO server."""
        self.events.record(now, "nmt", f"{NMT_NAMES[self.nmt]} -> {NMT_NAMES[None]}")
        self._leave_operational(self.nmt)
        self.nmt = None
        self.sdo = SdoServer(self.values, self.node_id, self._refuse, self._written)
        self._init_communication(now)
        self._cob_ids_changed()
        self._boot(now)

    # --- SDO ------------------------------------------------------------------------------

    def handle_sdo(self, payload: bytes, now: float) -> Out:
        if self.nmt not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            raise Ignored("sdo_not_served")
        self._now = now
        response = self.sdo.handle(payload)
        if response is not None:
            self._out.append(("sdo", encode_sdo_response(self.node_id, response)))
        return self._flush()

    def _refuse(self, index: int, subindex: int, value: Value) -> AbortCode | None:
        """SdoServer hook: what the drive cannot do."""
        if (index, subindex) == obj.MODES_OF_OPERATION and value not in ACCEPTED_MODES:
            return AbortCode.VALUE_RANGE_EXCEEDED
        return None

    def _written(self, index: int, subindex: int, value: Value) -> None:
        """SdoServer hook: react to a value stored."""
        now = self._now
        key = (index, subindex)
        if key == obj.CONTROLWORD:
            assert isinstance(value, int)
            self._controlword(value, now)
        elif key == obj.MODES_OF_OPERATION:
            self.values.set(*obj.MODES_OF_OPERATION_DISPLAY, value)
            self.events.record(now, "mode", value)
            self._apply_torque(now)
        elif key in (obj.TARGET_TORQUE, obj.MAX_TORQUE, obj.RATED_TORQUE,
                     POSITIVE_TORQUE_LIMIT, NEGATIVE_TORQUE_LIMIT):
            self._apply_torque(now)
        elif key in (obj.COMMUNICATION_CYCLE_PERIOD, obj.COMMUNICATION_TIMEOUT_PERIODS):
            self._configure_watchdog(now)
        elif key == obj.PRODUCER_HEARTBEAT_TIME:
            self._configure_heartbeat(now)
        elif key == obj.CONSUMER_HEARTBEAT_TIME:
            self._configure_consumer()
            self._cob_ids_changed()
        elif channel_of(index) is not None:
            self._read_layouts()
            self._cob_ids_changed()

    def _cob_ids_changed(self) -> None:
        if self.on_cob_ids_changed is not None:
            self.on_cob_ids_changed()

    # --- PDO and SYNC ---------------------------------------------------------------------

    def handle_rpdo(self, msg: can.Message, now: float) -> Out:
        """Keep RPDO1 for the next SYNC (CiA 301: a synchronous RPDO acts at the next SYNC)."""
        if self.nmt is not NmtState.OPERATIONAL:
            raise Ignored("rpdo_not_operational")
        layout = self._rpdo_live
        if layout is None:
            raise Ignored("rpdo_disabled")
        try:
            self._pending = layout.decode(msg)
        except PdoLengthError as exc:
            self._emcy(now, exc.emcy_code, self.values.get_int(*obj.ERROR_REGISTER))
            raise Ignored("rpdo_length", self._flush()) from None
        self._syncs_without_rpdo = 0
        self._rpdo_seen = True
        if self._comm_error == "rpdo":
            self._clear_comm_error(now)
        return self._flush()

    def sync_sample(self, now: float) -> Out:
        """SYNC steps 1-2: advance the plant, latch position and velocity, send TPDO1."""
        if self.nmt is None:
            return self._flush()
        self.syncs += 1
        self._sync_last = now
        if self._comm_error == "sync":
            self._clear_comm_error(now)
        reading = None
        if self._plant_wall is None:
            self._plant_wall = now  # first SYNC: the interval starts here
        else:
            reading = self._advance_to(now)
        position, velocity = reading or self._reading(self.plant)
        v = self.values
        v.put(obj.POSITION_ACTUAL, position)
        v.put(obj.VELOCITY_ACTUAL, velocity)
        if self.state is State.OPERATION_ENABLED:
            self._check_position_limits(position, now)  # before the TPDO: it shows Fault
        layout = self._tpdo_live
        if self.nmt is NmtState.OPERATIONAL and layout is not None:
            self._transmit_tpdo(layout)
        return self._flush()

    def _transmit_tpdo(self, layout: PdoLayout) -> None:
        kind = self.values.get_int(TPDO1.communication_index, 2)
        get = self.values.get
        msg = layout.encode_values([get(*key) for key in layout.keys])
        if kind == 0:  # synchronous acyclic: on SYNC when the data changed
            if msg.data == self._tpdo_last:
                return
            self._tpdo_last = bytes(msg.data)
        else:
            self._tpdo_syncs += 1
            if self._tpdo_syncs < kind:
                return
            self._tpdo_syncs = 0
        self._out.append(("tpdo", msg))

    def sync_apply(self, now: float) -> Out:
        """SYNC step 3: take the RPDO data received since the previous SYNC, set the torque."""
        if self.nmt is None:
            return self._flush()
        fields, self._pending = self._pending, None
        if fields is None:
            if self._rpdo_watch_armed():
                self._syncs_without_rpdo += 1
                if self._syncs_without_rpdo >= self._watch_periods:
                    self._timeout("rpdo", now)
        else:
            for key, value in fields.items():
                if key == obj.CONTROLWORD:
                    self._controlword(value, now)
                elif key == obj.MODES_OF_OPERATION:
                    if value in ACCEPTED_MODES:
                        self.values.put(key, value)
                        self.values.put(obj.MODES_OF_OPERATION_DISPLAY, value)
                else:
                    self.values.put(key, value)
        self._apply_torque(now)
        return self._flush()

    def handle_sync(self, now: float) -> Out:
        """All of one SYNC for this node (sample, then apply)."""
        return self.sync_sample(now) + self.sync_apply(now)

    def _reading(self, state) -> tuple[int, int]:
        """(0x6064 position, 0x606C velocity) the drive reads off a plant state."""
        return (wrap_i32(dynamics.read_encoder(state, self.p, self.cog)),
                clamp_i32(round(state[1] * self.cpr / TWO_PI)))

    def _advance_to(self, now: float) -> tuple[int, int] | None:
        """Integrate the plant from the last SYNC (realtime: or torque change) up to `now`;
        the reading of the new state when `integrate_ahead` had it ready."""
        if self._plant_wall is None:
            return None
        elapsed = now - self._plant_wall
        if elapsed < 0.0 and self.clock.realtime:  # stamped before the last step: no step
            return None
        cycle = self.values.get_int(*obj.COMMUNICATION_CYCLE_PERIOD)
        dt, nsub = self.clock.interval(cycle, elapsed)
        if self.clock.realtime and elapsed > MAX_REALTIME_STEP_S:
            self.events.record(now, "plant_gap", round(elapsed, 6))
        ahead, self._ahead = self._ahead, None
        reading = None
        if dt > 0.0:
            if ahead is not None and ahead[0] == (self.torque_nm, dt, nsub):
                self.plant[:] = ahead[1]
                reading = ahead[2]
            else:
                dynamics.advance(self.plant, self.torque_nm, dt, nsub, self.p, self.cog)
            self.plant_time += dt
        self._plant_wall = now
        return reading

    def integrate_ahead(self) -> None:
        """Lockstep: integrate the next period and read the encoder now, while the master
        computes, off the SYNC -> TPDO path.  The plant's only input over the period is the
        torque (the interval is the nominal period whatever the wall time), so
        `_advance_to` takes the result when torque and interval are still the ones used,
        and integrates itself otherwise: the same arithmetic either way, bit for bit."""
        if self.clock.realtime or self.nmt is None or self._plant_wall is None:
            return
        dt, nsub = self.clock.interval(self.values.get_int(*obj.COMMUNICATION_CYCLE_PERIOD),
                                       0.0)
        if dt > 0.0:
            state = self.plant.copy()
            dynamics.advance(state, self.torque_nm, dt, nsub, self.p, self.cog)
            self._ahead = ((self.torque_nm, dt, nsub), state, self._reading(state))

    # --- torque ---------------------------------------------------------------------------

    def torque_limits(self) -> tuple[int, int]:
        """(negative, positive) torque limits in per mille: 0x6072, 0x60E1, 0x60E0."""
        v = self.values
        limit = v.get_int(*obj.MAX_TORQUE)
        return (-min(limit, v.get_int(*NEGATIVE_TORQUE_LIMIT)),
                min(limit, v.get_int(*POSITIVE_TORQUE_LIMIT)))

    def torque_command(self) -> int:
        """Per mille of rated torque to apply now: 0x6071 clamped to the limits in OE + cst."""
        v = self.values
        if self.state is State.OPERATION_ENABLED and v.get(*obj.MODES_OF_OPERATION_DISPLAY) == CST:
            low, high = self.torque_limits()
            return max(low, min(high, v.get_int(*obj.TARGET_TORQUE)))
        return 0

    def _apply_torque(self, now: float) -> None:
        permille = self.torque_command()
        rated = self.values.get_int(*obj.RATED_TORQUE)
        # Exactly this expression: the offline simulator must agree bit for bit.
        torque = permille * ((rated / 1000.0) / 1000.0)
        if torque != self.torque_nm and self.clock.realtime and self.nmt is not None:
            self._advance_to(now)  # the old torque acted until now
        self.torque_permille = permille
        self.torque_nm = torque
        self.values.put(obj.TORQUE_ACTUAL, permille)
        self._update_statusword()

    def _update_statusword(self) -> None:
        """0x6041 from the state; bit 11 (internal limit) while 0x6071 is clamped."""
        low, high = self.torque_limits()
        limited = (
            self.state is State.OPERATION_ENABLED
            and not low <= self.values.get_int(*obj.TARGET_TORQUE) <= high
        )
        if (self.state, limited) != self._statusword_of:
            self._statusword_of = (self.state, limited)
            self.values.put(obj.STATUSWORD, statusword(self.state, internal_limit=limited))

    # --- CiA 402 state machine ------------------------------------------------------------

    def _controlword(self, controlword: int, now: float) -> None:
        previous, self._cw_previous = self._cw_previous, controlword
        self.values.put(obj.CONTROLWORD, controlword)
        self._command(controlword, previous, now, "controlword")

    def _command(self, controlword: int, previous: int, now: float, why: str) -> None:
        option = self.values.get_int(*obj.QUICK_STOP_OPTION)
        new, number = transition(self.state, controlword, previous, option)
        if number is not None:
            self._enter(new, number, now, why)

    def _enter(self, new: State, number: int, now: float, why: str) -> None:
        old, self.state = self.state, new
        self.events.record(now, "cia402", f"{old.value} -> {new.value} ({number}, {why})")
        if new is State.OPERATION_ENABLED:
            self._watch_since = now
            self._syncs_without_rpdo = 0
        if number == 15:  # fault reset: the errors are acknowledged
            self._comm_error = None
            self._clear_error(now)
        self._apply_torque(now)
        if new is State.QUICK_STOP_ACTIVE:
            # No speed loop: the quick stop "ramp" is torque off, finished at once.
            option = self.values.get_int(*obj.QUICK_STOP_OPTION)
            final = quick_stop_reaction(option).final_state
            if final is not State.QUICK_STOP_ACTIVE:
                self._enter(final, 12, now, "quick stop done")

    def inject_fault(self, now: float, code: int) -> Out:
        """A drive fault of its own (fault injection): EMCY with ``code``, then Fault."""
        self._device_fault(now, code, ErrorRegister.GENERIC, f"drive fault 0x{int(code):04X}")
        return self._flush()

    def _check_position_limits(self, position: int, now: float) -> None:
        """0x607D: fault when ``position`` leaves [min, max] (min = max = 0: no limits)."""
        v = self.values
        low = v.get_int(*obj.SOFTWARE_POSITION_LIMIT_MIN)
        high = v.get_int(*obj.SOFTWARE_POSITION_LIMIT_MAX)
        if low <= position <= high or low == high == 0:
            return
        # CiA 402 (IEC 61800-7-201) error codes: 0x8611 following error, 0x8612 reference
        # limit; the profile names no code for 0x607D itself, and "reference limit" is
        # the positioning controller's limit code (vendors that want more detail use
        # their own, e.g. maxon EPOS4 0x8A82 "software position limit error").
        self._device_fault(now, EmcyCode.REFERENCE_LIMIT,
                           ErrorRegister.GENERIC | ErrorRegister.DEVICE_PROFILE,
                           f"position {position} outside the software position limits "
                           f"[{low}, {high}] (0x607D)")

    def _device_fault(self, now: float, code: int, register: int, why: str) -> None:
        """An error of the drive itself: 0x603F, 0x1001, EMCY, then Fault (torque off)."""
        self.values.set(*obj.ERROR_CODE, int(code))
        self.values.set(*obj.ERROR_REGISTER, int(register))
        self._emcy(now, code, register)
        self._fault(now, why)
        self._apply_torque(now)

    def _fault(self, now: float, why: str) -> None:
        """Transitions 13 and 14: fault reaction (torque off at once), then Fault."""
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.events.record(now, "fault", why)
        self._enter(fault(self.state), 13, now, why)
        self._enter(fault_reaction_done(self.state), 14, now, "fault reaction done")

    def _abort_connection(self, now: float, why: str) -> None:
        """React to a lost connection as 0x6007 says (CiA 402-2: on heartbeat loss, NMT
        stopped, reset communication): for NMT stop/reset communication only while the
        power is on, for a timeout in any state."""
        option = self.values.get_int(*obj.ABORT_CONNECTION_OPTION)
        if why in ("nmt stopped", "reset communication") and self.state not in (
            State.OPERATION_ENABLED,
            State.QUICK_STOP_ACTIVE,
        ):
            return
        self.events.record(now, "abort_connection", f"{why}: option {option}")
        if option == 1:
            self._fault(now, why)
        elif option == 2:
            self._command(DISABLE_VOLTAGE, self._cw_previous, now, why)
        elif option == 3:
            self._command(QUICK_STOP, self._cw_previous, now, why)

    # --- errors and EMCY (CiA 301 EMCY protocol, error register 0x1001) -------------------

    def _emcy(self, now: float, code: int, register: int) -> None:
        if self.nmt in (None, NmtState.STOPPED):
            return
        self._out.append(("emcy", encode_emcy(self.node_id, code, register)))
        self.events.record_emcy(now, int(code))

    def _raise_error(self, now: float, code: int) -> None:
        self.values.set(*obj.ERROR_CODE, int(code))
        self.values.set(*obj.ERROR_REGISTER, int(COMM_ERROR_REGISTER))
        self._emcy(now, code, COMM_ERROR_REGISTER)

    def _clear_error(self, now: float) -> None:
        """Error reset: 0x603F, 0x1001 to 0 and EMCY 0x0000 (if an error stood)."""
        if self.values.get_int(*obj.ERROR_CODE) or self.values.get_int(*obj.ERROR_REGISTER):
            self.values.set(*obj.ERROR_CODE, 0)
            self.values.set(*obj.ERROR_REGISTER, 0)
            self._emcy(now, EmcyCode.NO_ERROR, 0)

    def _clear_comm_error(self, now: float) -> None:
        """The lost messages came back: a non-fault reaction's error goes away."""
        self._comm_error = None
        if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self._clear_error(now)

    def _timeout(self, cause: str, now: float) -> None:
        self._comm_error = cause
        self.events.record(now, "timeout", cause)
        self._raise_error(now, TIMEOUT_CODES[cause])
        self._abort_connection(now, f"{cause} timeout")

    # --- heartbeat and timers -------------------------------------------------------------

    def handle_heartbeat(self, heartbeat: Heartbeat, now: float) -> Out:
        if heartbeat.node_id == self.heartbeat_producer:
            if self._hb_last is None:
                self.events.record(now, "heartbeat_consumer", f"armed by node {heartbeat.node_id}")
            self._hb_last = now
            if self._comm_error == "heartbeat":
                self._clear_comm_error(now)
        return self._flush()

    def _watchdog_armed(self) -> bool:
        return (
            self._watch_s > 0.0
            and self.state is State.OPERATION_ENABLED
            and self._comm_error is None
            and self.nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)
        )

    def _rpdo_watch_armed(self) -> bool:
        return self._rpdo_seen and self.nmt is NmtState.OPERATIONAL and self._watchdog_armed()

    def _watchdog_deadline(self) -> float:
        """When the SYNC watchdog fires (inf: not armed)."""
        if not self._watchdog_armed():
            return math.inf
        return max(self._sync_last, self._watch_since) + self._watch_s

    def deadline(self) -> float:
        """The next time `poll` has something to do (monotonic seconds; inf: nothing)."""
        t = min(self._hb_next, self._watchdog_deadline())
        if self._hb_last is not None:
            t = min(t, self._hb_last + self._hb_timeout)
        return t

    def poll(self, now: float) -> Out:
        """Timers: heartbeat production, heartbeat consumer, SYNC/RPDO watchdog."""
        if self.nmt is None:
            return self._flush()
        if now >= self._hb_next:
            self._out.append(("heartbeat", encode_heartbeat(self.node_id, self.nmt)))
            self._hb_next = max(self._hb_next + self._hb_period, now)
        if self._hb_last is not None and now >= self._hb_last + self._hb_timeout:
            self._hb_last = None  # re-armed by the next heartbeat (CiA 301 heartbeat consumer)
            self._timeout("heartbeat", now)
        if now >= self._watchdog_deadline():
            self._timeout("sync", now)
        return self._flush()

    def shutdown(self, now: float) -> Out:
        """The process stops: disable voltage, torque 0."""
        self.events.record(now, "shutdown", "")
        self._command(DISABLE_VOLTAGE, self._cw_previous, now, "shutdown")
        self._apply_torque(now)
        return self._flush()

    # --- reporting ------------------------------------------------------------------------

    def summary(self) -> dict:
        return {
            "nmt": NMT_NAMES[self.nmt],
            "cia402": self.state.value,
            "events": self.events.entries,
            "emcy": self.events.emcy,
            "final_torque_permille": self.torque_permille,
            "theta_rad": float(self.plant[0]),
            "omega_rad_s": float(self.plant[1]),
            "position_counts": self.values.get_int(*obj.POSITION_ACTUAL),
            "plant_time_s": self.plant_time,
            "syncs": self.syncs,
        }
