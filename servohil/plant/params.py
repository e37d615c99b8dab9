"""Index layout of the float parameter vector that the numba plant kernels read.

One flat ``float64`` vector per axis keeps the kernels free of Python objects; the
machine description (``machine.py``) and the effects (``effects/``) fill it in.
Harmonic terms (cogging) live in a separate ``(k, 3)`` array of
``[amplitude N m, harmonic cycles/rev, phase rad]``.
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
N_PARAMS = 13
