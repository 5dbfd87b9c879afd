"""The paper's 12-state vector (Eq. 15) and 4-input vector (Eq. 16): index constants and names.

x = (x, y, z, vx, vy, vz, phi, theta, psi, p, q, r): position and velocity in ENU [m, m/s],
ZYX Euler angles [rad], body rates in FLU [rad/s]. u = (u1, u2, u3, u4) of Eqs. 10-13: collective
specific thrust [m/s^2] and the three body angular accelerations [rad/s^2] the rotors produce.
"""

from __future__ import annotations

X, Y, Z, VX, VY, VZ, PHI, THETA, PSI, P, Q, R = range(12)
N_STATES = 12
N_INPUTS = 4
POS = slice(X, Z + 1)
VEL = slice(VX, VZ + 1)
EULER = slice(PHI, PSI + 1)
RATES = slice(P, R + 1)

#: The outputs the paper tracks and integrates (Eq. 26): x, y, z, psi.
TRACKED = (X, Y, Z, PSI)

STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
STATE_UNITS = ("m", "m", "m", "m/s", "m/s", "m/s", "rad", "rad", "rad", "rad/s", "rad/s", "rad/s")
INPUT_NAMES = ("u1", "u2", "u3", "u4")
