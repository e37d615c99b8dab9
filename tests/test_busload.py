"""Worst-case frame lengths and the cycle's bus load."""

import pytest

from servohil.protocol.busload import BusLoad, frame_bits


def test_frame_bits_worst_case_stuffing():
    # the textbook figures: 0 data bytes 55 bits, 8 data bytes 135 bits
    assert frame_bits(0) == 55
    assert frame_bits(8) == 135
    assert [frame_bits(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    with pytest.raises(ValueError):
        frame_bits(9)


def test_two_axes_at_one_and_half_a_megabit():
    frames = (("SYNC", 0, 1.0), ("RPDO1", 4, 2.0), ("TPDO1", 8, 2.0), ("heartbeat", 1, 0.05))
    fast = BusLoad(frames, 1e-3, 1_000_000, "assumed")
    assert fast.bits_per_cycle == pytest.approx(55 + 2 * 95 + 2 * 135 + 0.05 * 65)
    assert fast.load == pytest.approx(0.51825)
    assert BusLoad(frames, 1e-3, 500_000, "--bitrate").load > 1.0
    assert "51.8 % of 1000 kbit/s" in fast.line()
