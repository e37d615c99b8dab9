"""Index layout of the float parameter vector that the numba plant kernels read.

One flat ``float64`` vector per axis keeps the kernels free of Python objects; the
machine description (``machine.py``) and the effects (``effects/``) fill it in.
Terms with a variable number of entries live in one ``(k, 4)`` table of rows
``[kind, a, b, c]`` (``TAB_*`` below).
"""

R = 0  # ball-screw constant lead / 2 pi [m/rad]
JT = 1  # total inertia at the motor J + R^2 (M + added mass) [N m s^2]
S0 = 2  # sigma0 bristle stiffness [N/m]
S1 = 3  # sigma1 bristle damping [N s/m]
S2 = 4  # sigma2 viscous friction [N s/m]
FCP = 5  # Coulomb level, v > 0 [N]
FSP = 6  # static level, v > 0 [N]
FCN = 7  # Coulomb level, v < 0 [N] (= FCP when symmetric)
FSN = 8  # static level, v < 0 [N] (= FSP when symmetric)
VS = 9  # Stribeck velocity [m/s]
GAIN = 10  # torque gain: applied torque = GAIN * commanded torque
LOAD = 11  # constant load torque at the motor [N m]
CPR = 12  # encoder counts per motor revolution
DELAY = 13  # transport delay of the torque command beyond the bus cycle [s]
TWO_MASS = 14  # 1: motor and table coupled through a spring (compliance, backlash)
STIFFNESS = 15  # coupling stiffness at the motor [N m/rad]
DAMPING = 16  # coupling damping at the motor [N m s/rad]
LOAD_SHARE = 17  # fraction of JT on the load (table) side of the coupling
BACKLASH = 18  # dead band of the coupling [rad at the motor]
SUBSTEP_RATE = 19  # sub-steps per second the stiffest mode needs (0: no constraint)
N_PARAMS = 20

TAB_COGGING = 0  # [kind, amplitude N m, harmonic /rev, phase rad] torque on the motor
TAB_POSITION_FRICTION = 1  # [kind, table position m, friction scale, 0] (sorted by position)
TAB_ENCODER = 2  # [kind, amplitude rad, harmonic /rev, phase rad] reading error
