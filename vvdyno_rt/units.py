"""Unit conversions (exact factors). Everything inside vvdyno-rt is SI; these are for config and display."""

import math

PSI_PA = 6894.757293168361  # 1 psi in Pa (lbf/in^2, exact from 0.45359237 kg * 9.80665 / 0.0254^2)
LBF_N = 4.4482216152605  # 1 lbf in N (exact)
MPH_MPS = 0.44704  # 1 mph in m/s (exact)
RPM_RAD_S = 2.0 * math.pi / 60.0
G = 9.80665


def rad_s_to_rpm(w: float) -> float:
    return w / RPM_RAD_S


def rpm_to_rad_s(n: float) -> float:
    return n * RPM_RAD_S
