"""The control core: pure math, no I/O, no clocks, no globals.

observer.py     torque observer (eq. 14, exact ZOH)
vehicle.py      road load and the virtual vehicle (eq. 4, 6)
feedforward.py  feedforward torque (eq. 15) and causal actuator inversion (eq. 16)
design.py       feedback synthesis by affine (Youla) parameterization, discretization, margins
feedback.py     the discrete feedback with anti-windup (both structures of DESIGN §2)
ringing.py      the cell torque's ringing meter, and the resonance guard's fallback (issue 11)
core.py         Controller: one step(measurement) -> command
"""
