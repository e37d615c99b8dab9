"""The controller configures drives built from foreign EDS files, and refuses what it cannot use.

The drives are canopen LocalNodes (`support.canopen_drive`) from tests/data/eds: TPDO1
invalid mapping only 0x6041 with types 255 and event-driven TPDO2/3; or types 254, PDO1
with an extra object, a gear, inverted polarity and another rated torque; or no CST.
Their dictionaries are read back after `--configure-only` and after a run; the order of
the master's SDO writes is checked against CiA 301's.
"""

from __future__ import annotations

import json

import pytest
from support.canopen_drive import CanopenDrive, Capture, wait_for
from support.canopen_drive import network as canopen_network
from support.control_runs import control_args
from support.eds import GEAR_POLARITY, MODE_IN_RPDO, NO_CST, PDO1_INVALID

from servohil.commands import cli, control
from servohil.errors import ServohilError
from servohil.protocol import scaling

pytestmark = pytest.mark.slow  # each test a `control` run
LIMIT_NM = 1.9  # the shipped model's torque limit (max_torque)


def _pdo_writes(d: CanopenDrive, comm: int) -> list[tuple[tuple[int, int], int]]:
    """The master's writes to one PDO's communication and mapping parameters, in order."""
    out = []
    for index, sub, data in d.writes:
        if index in (comm, comm + 0x200):
            out.append(((index, sub), int.from_bytes(data, "little")))
    return out


def _cia301_order(writes, comm: int, cob: int, entries: list[int], valid: bool,
                  timers: tuple[int, ...] = ()) -> None:
    """disable (bit 31: for a PDO found valid), count 0, the entries in order, the count,
    transmission type, the ``timers`` (sub-indices) zeroed, enable."""
    mapping = comm + 0x200
    if valid:
        assert writes[0][0] == (comm, 1) and writes[0][1] >> 31 == 1, writes
        writes = writes[1:]
    keys = [k for k, _v in writes]
    assert writes[0] == ((mapping, 0), 0), writes
    assert [v for k, v in writes[1:1 + len(entries)]] == entries
    assert keys[1:1 + len(entries)] == [(mapping, s) for s in range(1, len(entries) + 1)]
    assert writes[1 + len(entries):] == [((mapping, 0), len(entries)), ((comm, 2), 1),
                                         *[((comm, sub), 0) for sub in timers],
                                         ((comm, 1), cob)]


def _configured(glue_bus, capsys, eds) -> tuple[list[CanopenDrive], dict]:
    """Nodes 1 and 2 of ``eds`` after `control --configure-only`, and its JSON report."""
    network, channel = glue_bus
    drives = [CanopenDrive(network, n, eds) for n in (1, 2)]
    rc = control.main(control_args(channel, "--configure-only"))
    out = capsys.readouterr()
    assert rc == 0, out.err
    return drives, json.loads(out.out)


def test_configure_only_sets_up_a_drive_with_invalid_pdos_and_types_255(glue_bus, capsys):
    drives, report = _configured(glue_bus, capsys, PDO1_INVALID)
    assert report["configure_only"] is True
    for d, found in zip(drives, report["drives"], strict=True):
        n = d.id
        # the dictionary now holds what the master needs
        assert [d.get(0x1600, s) for s in range(3)] == [2, 0x6040_0010, 0x6071_0010]
        assert [d.get(0x1A00, s) for s in range(4)] == [3, 0x6041_0010, 0x6064_0020,
                                                        0x6077_0010]
        assert d.get(0x1400, 1) == 0x200 + n and d.get(0x1800, 1) == 0x180 + n
        assert d.get(0x1400, 2) == 1 and d.get(0x1800, 2) == 1
        assert d.get(0x1801, 1) >> 31 and d.get(0x1802, 1) >> 31  # the event-driven TPDOs
        assert d.get(0x6060) == 10 and d.get(0x6061) == 10
        assert (d.get(0x60C2, 1), d.get(0x60C2, 2)) == (1, -3)
        assert d.get(0x6072) == scaling.permille_within(LIMIT_NM, 0.64) == 2968
        # in CiA 301's order
        _cia301_order(_pdo_writes(d, 0x1400), 0x1400, 0x200 + n, [0x6040_0010, 0x6071_0010],
                      valid=True)
        _cia301_order(_pdo_writes(d, 0x1800), 0x1800, 0x180 + n,
                      [0x6041_0010, 0x6064_0020, 0x6077_0010], valid=False)
        # nothing enabled, no watchdog armed, never started
        assert d.controlwords == [] and d.written(0x1016, 1) == [] and 0x01 not in d.nmt
        assert found["counts_per_rev"] == 1 << 17 and found["identity"][3] is None
        rows = {(r["object"], r["why"]): r for r in found["configuration"]}
        assert rows[("0x1A00:0", "TPDO1: mapping count")]["read_back"] == "3"


def test_configure_only_maps_what_a_geared_inverted_drive_can(glue_bus, capsys):
    drives, report = _configured(glue_bus, capsys, GEAR_POLARITY)
    for d, found in zip(drives, report["drives"], strict=True):
        # 0x6077 cannot be mapped on this drive: left out, the rest mapped
        assert [d.get(0x1A00, s) for s in range(3)] == [2, 0x6041_0010, 0x6064_0020]
        assert [d.get(0x1600, s) for s in range(3)] == [2, 0x6040_0010, 0x6071_0010]
        assert d.get(0x1400, 2) == 1 and d.get(0x1800, 2) == 1  # were 254
        assert d.get(0x1801, 1) >> 31  # TPDO2 was valid, event-driven
        assert d.get(0x607E) == 0  # natural polarity
        limit = scaling.permille_within(LIMIT_NM, 0.95)
        assert limit == 2000
        assert d.get(0x6072) == d.get(0x60E0) == d.get(0x60E1) == limit
        assert found["counts_per_rev"] == 250_000  # 2^20 increments, gear 4, feed 10^6
        assert found["rated_torque_mNm"] == 950 and found["identity"][1:] == [None] * 3
        # the third entry refused (0x06040041): written, left out of the count
        writes = _pdo_writes(d, 0x1800)
        assert writes[:5] == [((0x1800, 1), 0x8000_0180 + d.id), ((0x1A00, 0), 0),
                              ((0x1A00, 1), 0x6041_0010), ((0x1A00, 2), 0x6064_0020),
                              ((0x1A00, 0), 2)]
        assert writes[5:] == [((0x1800, 2), 1), ((0x1800, 1), 0x180 + d.id)]


def test_configure_only_remaps_a_drive_that_takes_its_mode_by_rpdo(glue_bus, capsys):
    """RPDO1 and TPDO1 valid at type 255 (RPDO1 carrying 0x6060, TPDO1 with an inhibit
    time), TPDO2 valid at 254, a 2.39 N m motor, no 0x60C2, one 0x1016 entry: both PDO1
    disabled first, then CiA 301's order, the inhibit time zeroed while TPDO1 is invalid;
    the mode by SDO; TPDO2 disabled; 0x6072 in per mille of this motor."""
    drives, report = _configured(glue_bus, capsys, MODE_IN_RPDO)
    for d, found in zip(drives, report["drives"], strict=True):
        n = d.id
        assert [d.get(0x1600, s) for s in range(3)] == [2, 0x6040_0010, 0x6071_0010]
        assert [d.get(0x1A00, s) for s in range(4)] == [3, 0x6041_0010, 0x6064_0020,
                                                        0x6077_0010]
        assert d.get(0x1400, 2) == 1 and d.get(0x1800, 2) == 1  # were 255
        assert d.get(0x1801, 1) == 0x8000_0280 + n  # TPDO2 disabled
        assert d.get(0x6060) == d.get(0x6061) == 10
        assert d.get(0x6072) == scaling.permille_within(LIMIT_NM, 2.39) == 794
        assert all(index != 0x60C2 for index, _s, _v in d.writes)
        _cia301_order(_pdo_writes(d, 0x1400), 0x1400, 0x200 + n, [0x6040_0010, 0x6071_0010],
                      valid=True)
        _cia301_order(_pdo_writes(d, 0x1800), 0x1800, 0x180 + n,
                      [0x6041_0010, 0x6064_0020, 0x6077_0010], valid=True, timers=(3,))
        assert d.get(0x1800, 3) == 0  # its 1 ms inhibit time, on a synchronous TPDO
        assert d.controlwords == [] and d.written(0x1016, 1) == [] and 0x01 not in d.nmt
        assert found["counts_per_rev"] == 10_000 and found["rated_torque_mNm"] == 2390
        assert found["identity"][3] == "0x00012345"


def test_configure_only_makes_a_sync_producer_with_a_counter_a_consumer_of_ours(glue_bus,
                                                                             capsys):
    """0x1005 = 0x40000081 (the drive produces SYNC, at 0x081), 0x1019 = 4 (a counter in
    the SYNC), 0x1006 = 1000 µs: bit 30 cleared first (CiA 301: the COB-ID changes only
    then), the COB-ID 0x080; 0x1006 0 before 0x1019 = 0; all before any PDO is touched."""
    import canopen

    network, channel = glue_bus
    drives = [CanopenDrive(network, n, MODE_IN_RPDO) for n in (1, 2)]
    for d in drives:  # the defaults: an NMT reset communication restores them
        counter = canopen.objectdictionary.ODVariable("Synchronous counter overflow value",
                                                      0x1019)
        counter.data_type = canopen.objectdictionary.UNSIGNED8
        counter.access_type, counter.default = "rw", 4
        d.od.add_object(counter)
        d.od[0x1005].default, d.od[0x1006].default = 0x4000_0081, 1000
    rc = control.main(control_args(channel, "--configure-only"))
    assert rc == 0, capsys.readouterr().err
    for d in drives:
        assert (d.get(0x1005), d.get(0x1019), d.get(0x1006)) == (0x80, 0, 0)
        first = [(i, s, int.from_bytes(v, "little")) for i, s, v in d.writes[:4]]
        assert first == [(0x1005, 0, 0x81), (0x1005, 0, 0x80), (0x1006, 0, 0), (0x1019, 0, 0)]


def test_a_run_on_drives_that_take_their_mode_by_rpdo(glue_bus, capsys):
    network, channel = glue_bus
    drives = [CanopenDrive(network, n, MODE_IN_RPDO) for n in (1, 2)]
    rc = control.main(control_args(channel))
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert json.loads(out.out)["timing"]["cycles"] == 200
    for d in drives:
        wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
        assert d.controlwords[-2:] == [0x02, 0x00] and d.torques[-1] == 0
        assert d.state == "switch on disabled" and d.get(0x6061) == 10
        assert d.written(0x1016, 1) == [(0x7F << 16) | control.HEARTBEAT_TIMEOUT_MS["lockstep"], 0]


def test_a_drive_without_a_heartbeat_consumer_is_refused_at_the_dry_run(glue_bus, capsys):
    """No 0x1016: the drive could not notice a lost master, so it is never enabled."""
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, MODE_IN_RPDO), CanopenDrive(network, 2, MODE_IN_RPDO)]
    del drives[1].od[0x1016]
    rc = cli.main(["control", "--bus", f"virtual:{channel}", "--dry-run", "--no-record",
                   "--boot-timeout", "3"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "node 2 (y)" in err and "no consumer heartbeat time 0x1016" in err
    assert all(d.writes == [] and d.nmt == [] for d in drives)


def test_configure_only_prints_a_table_for_a_person(glue_bus, capsys):
    network, channel = glue_bus
    for n in (1, 2):
        CanopenDrive(network, n, PDO1_INVALID)
    args = control_args(channel, "--configure-only")
    args.json = False
    assert control.main(args) == 0
    text = capsys.readouterr().out
    assert "0x1801:1" in text and "TPDO2: disable" in text and "read back" in text
    assert text.rstrip().endswith("configured and read back; nothing was enabled")


def test_a_run_on_foreign_drives(glue_bus, capsys):
    network, channel = glue_bus
    capture = Capture(channel)
    drives = [CanopenDrive(network, 1, PDO1_INVALID), CanopenDrive(network, 2, GEAR_POLARITY)]
    rc = control.main(control_args(channel))
    frames = capture.stop()
    out = capsys.readouterr()
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == 0x000]
    assert nmt and all(cmd[1] in (1, 2) for cmd in nmt)  # addressed, never broadcast
    assert rc == 0, out.err
    summary = json.loads(out.out)
    assert summary["timing"]["cycles"] == 200 and summary["bridged_tpdo"] == 0
    for d in drives:
        wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
        assert d.nmt[0] == 0x82 and d.nmt[-1] == 0x80
        assert d.controlwords[-2:] == [0x02, 0x00] and d.torques[-1] == 0
        assert d.state == "switch on disabled"
        assert d.written(0x1016, 1) == [(0x7F << 16) | control.HEARTBEAT_TIMEOUT_MS["lockstep"], 0]


def test_a_drive_without_cst_is_refused_at_the_dry_run_reading_only(glue_bus, capsys):
    network, channel = glue_bus
    capture = Capture(channel)
    drives = [CanopenDrive(network, 1, NO_CST), CanopenDrive(network, 2)]
    rc = cli.main(["control", "--bus", f"virtual:{channel}", "--dry-run", "--no-record",
                   "--boot-timeout", "3"])
    frames = capture.stop()
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "node 1 (x)" in err and "cyclic synchronous torque" in err
    assert "Traceback" not in err
    assert frames, "the capture heard nothing"
    for msg in frames:  # SDO reads and their answers, nothing else (not even NMT)
        cob = msg.arbitration_id
        assert cob & 0x780 in (0x600, 0x580), Capture.line(msg)
        if cob & 0x780 == 0x600:
            assert msg.data[0] >> 5 in (2, 3, 4), Capture.line(msg)  # upload, or its abort
    assert all(d.writes == [] and d.nmt == [] for d in drives)


def test_a_drive_in_fault_is_not_reset_without_the_flag(glue_bus):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, GEAR_POLARITY, fault=0x7500), CanopenDrive(network, 2)]
    with pytest.raises(ServohilError) as err:
        control.main(control_args(channel))
    line = str(err.value)
    assert line.startswith("node 1 (x): in Fault")
    assert "0x603F = 0x7500" in line and "0x1001 = 0x" in line and "0x00007500" in line
    assert "--reset-faults" in line and "\n" not in line
    assert drives[0].controlwords == [] and drives[0].state == "fault"
    assert all(d.written(0x1016, 1) == [] for d in drives)  # nothing armed


def test_a_drive_in_fault_is_reset_with_the_flag(glue_bus, capsys):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, GEAR_POLARITY, fault=0x7500), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--reset-faults"))
    assert rc == 0, capsys.readouterr().err
    assert drives[0].controlwords[0] == 0x80  # fault reset, by RPDO, then the enable sequence
    assert "fault" in drives[0].states[:1] or drives[0].states[0] == "switch on disabled"


def test_the_dry_run_prints_the_faults_and_refuses(glue_bus, capsys):
    network, channel = glue_bus
    CanopenDrive(network, 1, GEAR_POLARITY, fault=0x8130)
    CanopenDrive(network, 2)
    args = control_args(channel, "--dry-run")
    args.json = False
    with pytest.raises(ServohilError, match="not reset without --reset-faults"):
        control.main(args)
    text = capsys.readouterr().out
    assert "error code 0x603F 0x8130" in text and "error history 0x1003 ['0x00008130']" in text
    assert "dry run: nothing was written or enabled" in text


def _torques(glue_bus, model) -> tuple[int, list[list[int]], list[int]]:
    network, channel = glue_bus
    drives = [CanopenDrive(network, n, GEAR_POLARITY) for n in (1, 2)]
    rc = control.main(control_args(channel, "--model", str(model), "--no-record"))
    for d in drives:
        wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
    return rc, [d.torques for d in drives], [d.position for d in drives]


def test_polarity_minus_one_inverts_position_and_torque_together(tmp_path, capsys):
    """The same lockstep run with the model's polarity = -1 on both axes: every torque the
    drives receive is negated, and so is every position they report (the loop's sign is
    unchanged, the crude plant integrates torque)."""
    import itertools

    from servohil.plant import machine

    text = machine.dumps(machine.load("model"))
    inverted = tmp_path / "inverted.toml"
    inverted.write_text(text.replace("node_id = 1\n", "node_id = 1\npolarity = -1\n")
                        .replace("node_id = 2\n", "node_id = 2\npolarity = -1\n"))
    assert {a.polarity for a in machine.load(str(inverted)).axes.values()} == {-1}
    plain = tmp_path / "plain.toml"
    plain.write_text(text)
    results = []
    for i, model in zip(itertools.count(), (plain, inverted)):
        channel = f"servohil-test-polarity-{i}-{id(results)}"
        network = canopen_network(channel)
        try:
            results.append(_torques((network, channel), model))
        finally:
            network.disconnect()
        capsys.readouterr()
    (rc1, t1, p1), (rc2, t2, p2) = results
    assert rc1 == rc2 == 0
    assert any(t1[0]) and t2 == [[-t for t in axis] for axis in t1]
    assert p2 == [-p for p in p1]
