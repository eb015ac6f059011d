"""The emulator: the truth model of what stands in for the dyno, the torque cell and the vehicle under test
(shaft, actuator, torque cell, driver, powertrain, stepped together by model.Plant), and emulator.py, the plant as
its own process on CAN. One line per module: docs/layout.md; the model: docs/emulator.md.
"""
