"""The emulator's plant stepping is exactly `dynamics.advance`, with the bus's one-cycle delay.

A torque sequence fed through RPDO1 at SYNCs in lockstep gives bit for bit the positions of
calling the plant kernel directly with the same per-mille torques one cycle later: what makes
a lockstep run over the bus reproduce `servohil simulate --delay 1`.
"""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from support.emulator import Script, make_emulator, rpdo

from servohil.emulator.units import wrap_i32
from servohil.plant import dynamics
from servohil.protocol import objects as obj


def run_sequence(torques_by_node: dict[int, list[int]], clock_period: float = 1e-3,
                 cycle_us: int = 0, substeps: int = 10):
    """Enable both nodes, then one RPDO + SYNC per torque; TPDO positions and the node."""
    emu, bus = make_emulator(period=clock_period, substeps=substeps)
    script = Script(emu, bus)
    for node in torques_by_node:
        if cycle_us:
            script.write(node, *obj.COMMUNICATION_CYCLE_PERIOD, cycle_us)
        script.enable(node)
    enable_syncs = emu.nodes[1].syncs
    n = len(next(iter(torques_by_node.values())))
    positions: dict[int, list[int]] = {node: [] for node in torques_by_node}
    for k in range(n + 1):
        for node, torques in torques_by_node.items():
            script.send(rpdo(node, 0x0F, torques[k] if k < n else 0))
        for node, fields in script.tpdos().items():
            positions[node].append(fields[1])
    return emu, enable_syncs, positions


def reference(node, enable_syncs: int, torques: list[int], dt: float, substeps: int):
    """The kernel called directly.

    SYNC s advances the plant with the torque set at SYNC s-1 (nothing at s = 1): the E
    enable SYNCs set no torque, so E zero-torque intervals come first, then torque k acts
    over the interval after torque SYNC k, and position k (latched at that SYNC) is the
    state after E + k intervals.
    """
    limit = node.values.get_int(*obj.MAX_TORQUE)
    scale = (node.values.get_int(*obj.RATED_TORQUE) / 1000.0) / 1000.0
    applied = [0.0] * enable_syncs + [max(-limit, min(limit, u)) * scale for u in torques]
    states = dynamics.simulate_open_loop(np.zeros(3), applied, dt, substeps, node.p, node.cog)
    counts = [wrap_i32(dynamics.encoder_counts(s[0], node.p)) for s in states]  # 0x6064
    return counts[enable_syncs - 1:], states


def test_known_torque_sequence_gives_the_kernels_positions_exactly():
    k = np.arange(400)
    x = [int(v) for v in np.round(60 * np.sin(2 * np.pi * k / 200))]
    y = [int(v) for v in np.round(-40 * np.sign(np.sin(2 * np.pi * k / 150)) + 3000 * (k == 7))]
    emu, enable_syncs, positions = run_sequence({1: x, 2: y})
    for node_id, torques in ((1, x), (2, y)):
        node = emu.nodes[node_id]
        expected, states = reference(node, enable_syncs, torques, 1e-3, 10)
        assert positions[node_id] == expected[: len(positions[node_id])]
        assert len(set(positions[node_id])) > 50  # it really moved
        # The whole plant state, bit for bit, after the last torque's interval.
        assert node.plant[:3].tolist() == states[-1].tolist()


@settings(max_examples=25, deadline=None)
@example(torques=[32, -1128] + [0] * 9, cycle_us=2000, substeps=1)  # diverges past int32
@given(torques=st.lists(st.integers(-3500, 3500), min_size=1, max_size=60),
       cycle_us=st.sampled_from([0, 500, 2000]), substeps=st.sampled_from([1, 10, 20]))
def test_any_sequence_cycle_and_substeps(torques, cycle_us, substeps):
    emu, enable_syncs, positions = run_sequence({1: torques}, cycle_us=cycle_us,
                                                substeps=substeps)
    dt = cycle_us * 1e-6 if cycle_us else 1e-3
    expected, _ = reference(emu.nodes[1], enable_syncs, torques, dt, substeps)
    assert positions[1] == expected[: len(positions[1])]


def test_position_wraps_as_int32():
    assert wrap_i32(2**31) == -(2**31)
    assert wrap_i32(-(2**31) - 1) == 2**31 - 1
    assert wrap_i32(12345) == 12345


def test_torque_expression_is_the_simulators():
    """Per mille -> N m exactly as written in the brief, for every representable value."""
    emu, bus = make_emulator()
    node = emu.nodes[1]
    rated = node.values.get_int(*obj.RATED_TORQUE)
    script = Script(emu, bus)
    script.enable(1)
    for permille in (-2968, -1, 1, 7, 333, 2968):
        script.write(1, *obj.TARGET_TORQUE, permille)
        assert node.torque_nm == permille * ((rated / 1000.0) / 1000.0)
    assert node.torque_nm == pytest.approx(2968 * 0.64e-3)
