"""The foreign CiA 402 EDS files of the tests (tests/data/eds), by the traits they imitate."""

from pathlib import Path

EDS_DIR = Path(__file__).resolve().parent.parent / "data" / "eds"
PDO1_INVALID = EDS_DIR / "pdo1_invalid.eds"
"""TPDO1 invalid mapping only 0x6041, RPDO1 only 0x6040, types 255, TPDO2/3 valid with event
timers, 0x1018 sub 4 empty (0x060A0023), no 0x1008, 2^17 increments, 0x60C2 present."""
GEAR_POLARITY = EDS_DIR / "gear_polarity.eds"
"""Types 254, PDO1 mapping 0x6040+0x6060 / 0x6041+0x6061, 0x6076 = 950 mN m, 2^20 increments
with gear 4:1 and feed 10^6 (250 000 units per motor revolution), 0x607E = 0xC0,
0x60E0/0x60E1, 0x1003, 0x1018 subs 0-1, quick stop option 6."""
NO_CST = EDS_DIR / "no_cst.eds"
"""No 0x6071, 0x6502 bit 9 clear: cannot run cyclic synchronous torque."""
MODE_IN_RPDO = EDS_DIR / "mode_in_rpdo.eds"
"""RPDO1 valid at type 255 mapping 0x6040+0x6060, TPDO1 valid at 255 with an inhibit time,
TPDO2 valid at 254 (20 ms event timer), 0x6076 = 2390 mN m, 10 000 increments, one 0x1016
entry, no 0x60C2, 0x1018 complete, quick stop option 1."""
FOREIGN = (PDO1_INVALID, GEAR_POLARITY, MODE_IN_RPDO)
"""The foreign drives a CST master can configure."""
