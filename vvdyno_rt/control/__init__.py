"""The control core: pure math, no I/O, no clocks, no globals (it imports with numpy alone).

Its modules, one line each, are in docs/layout.md; the design they implement in docs/controller.md.
"""
