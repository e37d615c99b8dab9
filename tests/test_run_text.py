"""What `servohil run` says: the one line of a failure or an interruption, the summary."""

from __future__ import annotations

from servohil.commands.run import Outcome, failure_line, interrupted_line
from servohil.commands.summary import run_text

BUS_ERROR = "servohil: error: cannot open bus 'socketcan:vcan0': [Errno 19] No such device"


def test_the_same_error_from_both_children_is_said_once():
    out = Outcome(controller=(2, "", BUS_ERROR + "\n"), emulator=(2, "", BUS_ERROR + "\n"))
    line = failure_line(out)
    assert line == ("controller failed (exit 2): cannot open bus 'socketcan:vcan0': "
                    "[Errno 19] No such device")


def test_different_errors_are_joined_and_a_dead_emulator_comes_first():
    out = Outcome(controller=(2, "", "servohil: error: boot timeout\n"),
                  emulator=(2, "", "servohil: error: plant.toml: no such file\n"))
    assert failure_line(out) == ("controller failed (exit 2): boot timeout; emulator: "
                                 "plant.toml: no such file")
    out.emulator_died = True
    assert failure_line(out) == ("the emulator stopped (exit 2): plant.toml: no such file; "
                                 "controller: boot timeout")


def test_interrupted_line_says_how_far_the_run_got():
    running = {"timing": {"cycles": 12000}, "stopped_nodes": [1, 2],
               "interrupted_during": "running"}
    assert interrupted_line("SIGINT", running, None, 20.0, "/x/logs/r1", 30.0) == (
        "interrupted by SIGINT after 12.0 s of 30 s; drives stopped; log at /x/logs/r1/")
    enabling = {"stopped_nodes": [1, 2], "interrupted_during": "enabling drives"}
    assert interrupted_line("SIGTERM", enabling, None, 9.3, "/x/l", 30.0) == (
        "interrupted by SIGTERM after 9.3 s, while enabling drives; drives stopped; "
        "log at /x/l/")
    assert interrupted_line("SIGINT", None, "designing the observer", 4.0, "/x/l", 30.0) == (
        "interrupted by SIGINT after 4.0 s, during start-up; nothing was enabled; "
        "nothing recorded")


def test_summary_spells_units_and_warns():
    s = {"settings": {"reference": "paper1", "duration_s": 30.0, "clock": "realtime",
                      "model": "model (shipped)", "dob": {"x": "asym"}, "quantize": "shaped",
                      "bus": "udp_multicast", "torque_limit_nm": {"x": 1.9}},
         "axes": {"x": {"rms_error_counts": 94.1, "max_error_counts": 134.5,
                        "rms_error_um": 0.753, "max_error_um": 1.076}},
         "timing": {"clock": "realtime", "cycles": 30000, "missed_cycles": 188,
                    "period_error_us": {"p50": 0.6, "p99": 1.1, "max": 13974.0},
                    "compute_us": {"p99": 177.0}},
         "bridged_tpdo": 3, "late_tpdo": 0,
         "frames": {"controller": {"sent": {"sync": 30000}, "received": {"tpdo1": 29997},
                                   "bad": {}},
                    "lost": {"controller_to_emulator": {"sync": 0},
                             "emulator_to_controller": {"tpdo1": 3}}}}
    text = run_text(s)
    assert "tracking error RMS 94.1 counts = 0.753 µm, max 134.5 counts = 1.076 µm" in text
    assert "missed cycles: 188 of 30,000 (0.63 %)" in text
    assert "real time" not in text and " um" not in text and "{" not in text
    assert "lost emulator → controller 3 TPDO1s" in text
    warnings = [ln for ln in text.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 3
    assert "14.0 ms late, more than one period" in warnings[0]


def test_late_answers_are_put_down_to_the_machine():
    """TPDOs the emulator withheld (SYNCs it handled too late): a warning says the machine
    did not keep 1 kHz; without any, nothing is said."""
    from servohil.commands.summary import late_answers

    s = {"settings": {"reference": "paper1", "duration_s": 3.0, "clock": "realtime",
                      "model": "model (shipped)", "dob": {"x": "asym"}, "quantize": "shaped",
                      "bus": "udp_multicast", "torque_limit_nm": {"x": 1.9}},
         "axes": {}, "stop_reason": "node 1: no TPDO for 10 cycles in a row",
         "frames": {"controller": {"sent": {}, "received": {}, "bad": {}},
                    "emulator": {"sent": {"tpdo1": 50, "tpdo_withheld_late": 64}},
                    "lost": {}}}
    text = run_text(s)
    assert ("warning: the emulator withheld 64 TPDOs, their SYNCs handled too late for an "
            "answer to count: the machine did not let it keep 1 kHz") in text
    s["frames"]["emulator"]["sent"]["tpdo_withheld_late"] = 0
    assert late_answers(s) is None
    assert "withheld" not in run_text(s)
