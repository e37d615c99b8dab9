"""servohil: a hardware-in-the-loop style bench for precision servo axes over CANopen CiA 402.

Subpackages, each importing only from those listed before it:
protocol (CANopen codecs), plant (ball-screw physics and the machine description),
controller (PTC + LuGre DOB, the pure control law and its loop), emulator (the drive
emulator process), telemetry (recording, reading, replay), analysis (model vs
measurement). Emulator and controller never import each other: they meet on the bus.
"""

__version__ = "0.1.0"
