"""The emulator's truth model: what stands in for the dyno, the torque cell and the vehicle under test.

shaft.py       common vehicle-dyno shaft (eq. 1), rigid or (shaft.resonance_hz) torsionally compliant
actuator.py    swashplate pump/motor with limits, efficiency per mode, dP moving in its band (eq. 9), optional slew limit
torque_cell.py torque cell per DESIGN §1 with noise, resolution and transport delay; speed encoder
driver.py      PI virtual driver on the drive-cycle speed (paper Fig. 7)
powertrain.py  the vehicle under test: torque lag and limit
model.py       Plant: all of the above, stepped once per control period; the reported dP (held, noisy)
"""
